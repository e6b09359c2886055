"""3. Corruption: a flipped bit, a truncation or a deleted file (or shard) in a feature cache or a
checkpoint is detected, named in the error, and training refuses to start.

"Named" means the error message contains the damaged file's name (or the shard's); "refuses"
means `train()` raises before it writes anything (a fresh run directory is never created; a
resumed run never reaches its first step). The CLI turns the error into one line and an exit code.
"""

from __future__ import annotations

import random
import shutil
from pathlib import Path

import pytest

from iga_jax.errors import CacheError, CheckpointError
from tests.conftest import iga
from tests.reliability.conftest import (
    CACHE_OVERRIDES,
    REF_OVERRIDES,
    TRAIN_OVERRIDES,
    params_digest,
    tiny_config,
)
from tests.reliability.report import FULL, Row, size

KINDS = ("flip", "truncate", "delete")


def damage(path: Path, kind: str, rng: random.Random) -> str:
    """Damage one file in place; returns what was done, for the failure message."""
    if kind == "delete":
        path.unlink()
        return f"deleted {path.name}"
    data = bytearray(path.read_bytes())
    if kind == "truncate":
        n = rng.randrange(len(data)) if data else 0
        path.write_bytes(bytes(data[:n]))
        return f"truncated {path.name} {len(data)} -> {n} bytes"
    i, bit = rng.randrange(len(data)), rng.randrange(8)
    data[i] ^= 1 << bit
    path.write_bytes(bytes(data))
    return f"flipped bit {bit} of byte {i} of {path.name}"


def _cache_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


def _trials(files: list, rng: random.Random, light: int) -> list[tuple]:
    """Every (file, kind) in the full run (plus as many random flips again); a sample otherwise."""
    every = [(f, k) for f in files for k in KINDS]
    if FULL:
        return every + [(rng.choice(files), "flip") for _ in range(len(files))]
    return rng.sample(every, light)


def test_cache_corruption_detected_named_and_refused(small_cache, tmp_path, report):
    from iga_jax.train.trainer import train

    rng = random.Random(3)
    rels = [p.relative_to(small_cache) for p in _cache_files(small_cache)]
    shards = sorted(p.name for p in (small_cache / "shards").iterdir())
    trials = _trials(rels, rng, size(6, 0)) + [(Path("shards") / s, "rmtree") for s in (shards if FULL else shards[:1])]
    cfg = tiny_config()
    detected = named = refused = 0
    for t, (rel, kind) in enumerate(trials):
        root = tmp_path / f"c{t}"
        shutil.copytree(small_cache, root)
        if kind == "rmtree":
            shutil.rmtree(root / rel)
            what = f"deleted shard {rel.name}"
        else:
            what = damage(root / rel, kind, rng)
        with pytest.raises(CacheError) as e:
            from iga_jax.cache import FeatureCache

            FeatureCache(root).verify()
        detected += 1
        msg = str(e.value)
        assert rel.name in msg or (rel.parent.name in msg and rel.parent.name.startswith("shard-")), (what, msg)
        named += 1
        run = tmp_path / f"r{t}"
        with pytest.raises(CacheError):
            train(cfg, run, root)
        assert not run.exists(), what  # nothing written: the bad cache was refused before the run dir
        refused += 1
        shutil.rmtree(root)
    assert detected == named == refused == len(trials)
    report.add(Row(
        key="corruption-cache", section="3",
        fault_class="feature cache corruption: flipped bit / truncation / deletion of every file "
        "(shards, text table, manifest.json), deleted shard directories",
        trials=len(trials), ok=detected, lost="none used: training refused to start every time",
        test="tests/reliability/test_corruption.py::test_cache_corruption_detected_named_and_refused",
        detail=f"{len(rels)} files; the damaged file or shard named in the error {named}/{len(trials)}; train() refused {refused}/{len(trials)}",
    ))


def test_checkpoint_corruption_detected_named_and_refused(small_cache, reference_run, tmp_path, report):
    from iga_jax.train.checkpoint import SEAL
    from iga_jax.train.trainer import train

    rng = random.Random(5)
    newest = max(int(p.name) for p in (reference_run / "checkpoints").iterdir() if p.name.isdigit())
    step_dir = Path("checkpoints") / str(newest)
    rels = sorted(p.relative_to(reference_run) for p in (reference_run / step_dir).rglob("*") if p.is_file())
    assert any(r.name == SEAL for r in rels)
    items = sorted(p.name for p in (reference_run / step_dir).iterdir() if p.is_dir())
    trials = _trials(rels, rng, size(6, 0)) + [(step_dir / i, "rmtree") for i in (items if FULL else items[:1])]
    cfg = tiny_config(*REF_OVERRIDES)
    detected = named = rolled_back = 0
    for t, (rel, kind) in enumerate(trials):
        run = tmp_path / f"r{t}"
        shutil.copytree(reference_run, run)
        if kind == "rmtree":
            shutil.rmtree(run / rel)
            what = f"deleted item {rel.name}"
        else:
            what = damage(run / rel, kind, rng)
        before = (run / "metrics.jsonl").read_text()
        if rel.name == SEAL and kind == "delete":
            # Without its seal a step is what a kill between orbax's commit and the seal leaves:
            # an interrupted save. The resume goes back to the previous sealed step and redoes
            # the rest, ending equal to the uninterrupted run (nothing unverified is restored).
            train(cfg, run, small_cache, resume=True)
            assert params_digest(run) == params_digest(reference_run), what
            rolled_back += 1
            shutil.rmtree(run)
            continue
        with pytest.raises(CheckpointError) as e:
            train(cfg, run, small_cache, resume=True)
        detected += 1
        msg = str(e.value)
        # The file's path inside the step (e.g. params/ocdbt.process_0/d/ab12...) or the seal itself.
        inner = rel.relative_to(step_dir).as_posix()
        assert inner in msg or (rel.name == SEAL and SEAL in msg) or (kind == "rmtree" and f"{inner}/" in msg), (what, msg)
        named += 1
        assert (run / "metrics.jsonl").read_text() == before, what  # refused before the first step
        shutil.rmtree(run)
    report.add(Row(
        key="corruption-checkpoint", section="3",
        fault_class="checkpoint corruption: flipped bit / truncation / deletion of every file of the newest step "
        "(orbax params, opt, data, meta, metadata, the seal), deleted item directories; then `--resume`",
        trials=len(trials), ok=detected + rolled_back,
        lost="none used: the resume refused to start (or, seal deleted, went back to the previous sealed step)",
        test="tests/reliability/test_corruption.py::test_checkpoint_corruption_detected_named_and_refused",
        detail=f"{len(rels)} files in the step; refused with the damaged file named {named}/{len(trials) - rolled_back}; "
        f"seal deleted = an interrupted save: resumed from the previous step, final params equal {rolled_back}/{rolled_back}",
    ))


def test_cli_refuses_in_one_line(small_cache, reference_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(reference_run, run)
    newest = max(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    target = next(p for p in sorted((run / "checkpoints" / str(newest) / "params").rglob("*")) if p.is_file() and p.stat().st_size > 8)
    damage(target, "flip", random.Random(0))
    args = ["--config", "tiny", *CACHE_OVERRIDES, *TRAIN_OVERRIDES, *REF_OVERRIDES]
    r = iga("train", "--cache", str(small_cache), "--workdir", str(run), *args, "--resume")
    assert r.returncode == CheckpointError.exit_code, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and target.name in lines[0] and "sha256 mismatch" in lines[0], r.stderr[-2000:]
    if FULL:
        cache = tmp_path / "cache"
        shutil.copytree(small_cache, cache)
        damage(cache / "shards" / "shard-00001" / "vision.npy", "flip", random.Random(1))
        r = iga("train", "--cache", str(cache), "--workdir", str(tmp_path / "new"), *args)
        assert r.returncode == CacheError.exit_code and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
        assert "shard-00001" in r.stderr and "vision.npy" in r.stderr and not (tmp_path / "new").exists()
