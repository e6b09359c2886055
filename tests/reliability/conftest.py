"""Fixtures of the reliability suite: the report, a tiny feature cache, a reference training run.

`make test` runs every test here with a few trials; `make reliability` (IGA_RELIABILITY=full)
runs the full counts and writes docs/RELIABILITY.md (tests/reliability/report.py).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from tests.reliability.report import FULL, Report

# A smaller cache than the tiny config's default: the faults, not the data, are what is tested.
CACHE_OVERRIDES = ["data.synth_train=64", "data.synth_val=16", "data.shard_size=16"]
TRAIN_OVERRIDES = ["train.log_every=1", "train.eval_every=0", "train.progress=false", "train.batch_size=8", "train.warmup_steps=2"]
# The reference run: long enough in the full run for 12 kills, a few checkpoints otherwise.
REF_STEPS, REF_CKPT = (48, 2) if FULL else (8, 2)
REF_OVERRIDES = [f"train.steps={REF_STEPS}", f"train.ckpt_every={REF_CKPT}", "train.keep_ckpts=3"]


@pytest.fixture(scope="session")
def report():
    r = Report()
    yield r
    r.write()


def tiny_config(*overrides: str):
    from iga_jax import config

    return config.get_config("tiny", [*CACHE_OVERRIDES, *TRAIN_OVERRIDES, *overrides])


@pytest.fixture(scope="session")
def small_cache(tmp_path_factory) -> Path:
    from iga_jax.data.synth_cache import build_synthetic_cache

    return build_synthetic_cache(tiny_config(), tmp_path_factory.mktemp("rel-cache") / "cache")


@pytest.fixture(scope="session")
def reference_run(small_cache, tmp_path_factory) -> Path:
    """An uninterrupted run trained in this process (the code path of `iga train`), shared by the
    pre-emption (the result to equal), corruption (sealed steps to damage) and determinism tests."""
    from iga_jax.train.trainer import train

    run = tmp_path_factory.mktemp("ref") / "run"
    train(tiny_config(*REF_OVERRIDES), run, small_cache)
    return run


def params_digest(run: Path) -> dict[str, str]:
    """sha256 of every inference parameter array of a run's newest checkpoint."""
    import hashlib

    import numpy as np
    from flax import nnx

    from iga_jax.train.evaluate import load_run

    _, model, step = load_run(run)
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    out = {"/".join(map(str, k)): hashlib.sha256(np.ascontiguousarray(np.asarray(v[...])).tobytes()).hexdigest() for k, v in flat}
    out["_step"] = str(step)
    return out


def losses(run: Path) -> list[tuple[int, float]]:
    from iga_jax.train.writers import read_metrics

    return [(r["step"], r["loss"]) for r in read_metrics(run / "metrics.jsonl") if "loss" in r]


@pytest.fixture
def tmpfs(tmp_path):
    """mount(size_bytes) -> a fresh tmpfs of that size under tmp_path (root only; else skip)."""
    mounted: list[Path] = []

    def mount(nbytes: int) -> Path:
        d = tmp_path / f"fs{len(mounted)}"
        d.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={nbytes}", "tmpfs", str(d)], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN): {r.stderr.strip() or r.returncode}")
        mounted.append(d)
        return d

    yield mount
    for d in reversed(mounted):
        subprocess.run(["umount", "-l", str(d)], capture_output=True)
        shutil.rmtree(d, ignore_errors=True)
