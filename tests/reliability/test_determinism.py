"""8. Determinism: two runs of synth -> cache -> train with the same seeds give identical artefacts.

Compared: every file of the two caches (byte for byte, manifest included), every parameter and
optimizer array of the final checkpoints, and the loss logs. The run directories differ only in
wall-clock fields (metrics "time", orbax's timestamps), which are left out. The full run does it
through the CLI, in fresh processes, from PyBullet scenes (`iga data synth`) through `iga cache
build` (random OWL-ViT, MiniLM) to `iga train`; the light one synthesises the cache and trains
in this process.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from iga_jax import io
from tests.conftest import ROOT
from tests.reliability.conftest import REF_OVERRIDES, TRAIN_OVERRIDES, losses, tiny_config
from tests.reliability.report import FULL, Row


def _combine(items: dict[str, str]) -> str:
    h = hashlib.sha256()
    for k in sorted(items):
        h.update(f"{k}={items[k]};".encode())
    return h.hexdigest()


def artefact_hashes(cache: Path, run: Path) -> dict[str, str]:
    from flax import nnx

    from iga_jax.train.checkpoint import Checkpointer
    from iga_jax.train.evaluate import load_run

    cache_files = {p.relative_to(cache).as_posix(): io.sha256_file(p) for p in sorted(cache.rglob("*")) if p.is_file()}
    cfg, model, step = load_run(run)
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    from iga_jax.train.trainer import make_optimizer

    # An optimizer of the same structure, so the Adam moments are restored and compared too.
    opt = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
    restored = Checkpointer(run / "checkpoints", read_only=True).restore(params, nnx.to_pure_dict(nnx.state(opt)))
    assert restored is not None and restored[0] == step
    import jax

    def tree_digest(tree) -> str:
        leaves = jax.tree_util.tree_leaves_with_path(tree)
        return _combine({jax.tree_util.keystr(k): hashlib.sha256(np.ascontiguousarray(np.asarray(v)).tobytes()).hexdigest() for k, v in leaves})

    return {
        "cache: manifest.json": cache_files["manifest.json"],
        f"cache: all {len(cache_files)} files": _combine(cache_files),
        f"checkpoint step {step}: params": tree_digest(restored[1]),
        f"checkpoint step {step}: optimizer state": tree_digest(restored[2]),
        f"checkpoint step {step}: data iterator state": hashlib.sha256(repr(sorted(restored[3].items())).encode()).hexdigest(),
        "metrics.jsonl: losses": hashlib.sha256(repr(losses(run)).encode()).hexdigest(),
    }


def _cli(*args: str) -> None:
    env = {**os.environ}
    r = subprocess.run([sys.executable, "-m", "iga_jax.cli", *args], cwd=ROOT, capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]


def test_same_seeds_same_artefacts(small_cache, reference_run, tmp_path, report, monkeypatch):
    runs, data = {}, {}
    if FULL:
        # The real chain: PyBullet scenes -> random OWL-ViT + MiniLM features -> training, twice.
        monkeypatch.setenv("IGA_HOME", str(tmp_path / "iga_home"))
        tiny384 = ["--config", "tiny", "model.text_dim=384"]
        # Both runs use the same paths (the manifest records the dataset's path), one after the other.
        ds, cache, run = tmp_path / "data", tmp_path / "cache", tmp_path / "run"
        for k in ("a", "b"):
            _cli("data", "synth", "--out", str(ds), "--scenes", "4", "--size", "96x72", "--workers", "1", "--seed", "5")
            _cli("cache", "build", *tiny384, "--data", str(ds), "--out", str(cache), "--vision", "owlvit-random:tiny", "--text", "minilm")
            _cli("train", *tiny384, "--cache", str(cache), "--workdir", str(run), *TRAIN_OVERRIDES, *REF_OVERRIDES)
            files = {p.relative_to(ds).as_posix(): io.sha256_file(p) for p in sorted(ds.rglob("*")) if p.is_file()}
            data[k] = {f"dataset: all {len(files)} files": _combine(files)}
            for p in (ds, cache, run):
                p.rename(p.with_name(f"{p.name}-{k}"))
            runs[k] = (tmp_path / f"cache-{k}", tmp_path / f"run-{k}")
    else:
        from iga_jax.data.synth_cache import build_synthetic_cache
        from iga_jax.train.trainer import train

        cache_b = build_synthetic_cache(tiny_config(), tmp_path / "cache-b")
        train(tiny_config(*REF_OVERRIDES), tmp_path / "run-b", cache_b)
        runs = {"a": (small_cache, reference_run), "b": (cache_b, tmp_path / "run-b")}
    a, b = ({**data.get(k, {}), **artefact_hashes(*runs[k])} for k in ("a", "b"))
    assert a == b, {k: (a[k], b.get(k)) for k in a if a[k] != b.get(k)}
    for name in a:
        report.add_hashes(name, {"a": a[name][:16], "b": b[name][:16]})
    report.add(Row(
        key="determinism", section="8",
        fault_class="determinism: `iga data synth` -> `iga cache build` -> `iga train` twice with the same seeds, in fresh processes",
        trials=len(a), ok=sum(a[k] == b[k] for k in a), lost="n/a",
        test="tests/reliability/test_determinism.py::test_same_seeds_same_artefacts",
        detail="ok = artefacts identical (cache files byte-equal; params, Adam state, iterator state, losses); hashes below",
    ))
