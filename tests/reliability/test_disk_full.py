"""4. Disk full: writes to a tiny tmpfs that fills up fail with one clear error, and what was on
disk before (the previous checkpoint, the committed cache shards) stays intact and usable.

The tests mount their own tmpfs (root only; skipped with the reason otherwise) and fill it with a
ballast file, leaving a few kB, so the next write hits ENOSPC for real.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from iga_jax import io
from iga_jax.errors import DiskFullError
from tests.conftest import ROOT, iga
from tests.reliability.conftest import CACHE_OVERRIDES, REF_OVERRIDES, TRAIN_OVERRIDES, losses, params_digest
from tests.reliability.report import FULL, Row


def fill(fs: Path, leave: int) -> Path:
    """Fill `fs` with a ballast file until ENOSPC, then give back `leave` bytes."""
    ballast = fs / "ballast"
    # Unbuffered: a buffered file would retry its unwritten tail at close() and raise ENOSPC there.
    with open(ballast, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
    size = ballast.stat().st_size
    os.truncate(ballast, max(size - leave, 0))
    return ballast


def _tree_hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): io.sha256_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


def test_cache_append_on_a_full_disk(small_cache, tmpfs, tmp_path, report):
    from iga_jax.cache import CacheWriter, FeatureCache

    fs = tmpfs(4 << 20)
    root = fs / "cache"
    shutil.copytree(small_cache, root)
    before = _tree_hashes(root)
    old = FeatureCache(root)
    fill(fs, leave=8192)
    trials = ok = 0
    with CacheWriter(root, encoders=old.encoders, shapes=old.shapes, shard_size=16) as w:
        rng = np.random.default_rng(0)
        for i in range(16):
            w.text_row(f"new instruction {i}", rng.normal(size=old.shapes.text_dim))
        with pytest.raises(DiskFullError) as e:
            for i in range(16):
                w.add(vision=rng.normal(size=old.shapes.vision), instruction=f"new instruction {i}",
                      text_embedding=np.zeros(old.shapes.text_dim), target=np.zeros(old.shapes.map), region=np.zeros(old.shapes.map),
                      sample_id=f"new-{i}", image_id=f"new-{i}", split="train")
            w.flush()  # a shard is written at the next image boundary or here
        trials += 1
        msg = str(e.value)
        assert "disk full" in msg and "shard" in msg and "\n" not in msg, msg
        # Nothing committed half-way: the cache verifies with its old count and its files are unchanged.
        assert FeatureCache(root).verify()["samples"] == old.count
        assert {k: v for k, v in _tree_hashes(root).items() if not k.startswith("shards/.tmp")} == before
        ok += 1
        w._pending.clear()  # leave the with-block without retrying the failed shard
    # The CLI: a new cache on a full disk is one line and exit code 19.
    fs2 = tmpfs(256 << 10)
    r = iga("cache", "synth", "--config", "tiny", "--out", str(fs2 / "c"), *CACHE_OVERRIDES)
    trials += 1
    assert r.returncode == DiskFullError.exit_code, r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1 and "disk full" in r.stderr, r.stderr[-2000:]
    ok += 1
    report.add(Row(
        key="disk-full-cache", section="4",
        fault_class="disk full during a cache build: appending a shard to a cache on a full tmpfs; `iga cache synth` onto a 256 kB tmpfs",
        trials=trials, ok=ok, lost="none (the cache verifies with its old count, every file byte-identical)",
        test="tests/reliability/test_disk_full.py::test_cache_append_on_a_full_disk",
        detail="ok = one-line DiskFullError (exit 19) and the previous cache intact",
    ))


def test_checkpoint_save_on_a_full_disk(reference_run, tmpfs, report):
    from flax import nnx

    from iga_jax.train.checkpoint import Checkpointer, check_seal
    from iga_jax.train.evaluate import load_run

    _, model, _ = load_run(reference_run)
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    fs = tmpfs(8 << 20)
    ck = Checkpointer(fs / "ckpt")
    ck.save(1, params=params, opt=params, data={"a": 1}, meta={"step": 1})
    ck.wait()
    fill(fs, leave=16384)
    with pytest.raises(DiskFullError) as e:
        ck.save(2, params=params, opt=params, data={"a": 2}, meta={"step": 2})
        ck.wait()
    msg = str(e.value)
    assert "disk full" in msg and "\n" not in msg, msg
    assert check_seal(fs / "ckpt" / "1")
    ro = Checkpointer(fs / "ckpt", read_only=True)
    step, restored = ro.restore_params(params)
    assert step == 1
    for a, b in zip(jax_leaves(restored), jax_leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)
    ro.close()
    try:
        ck.close()
    except DiskFullError:
        pass
    report.add(Row(
        key="disk-full-checkpoint", section="4",
        fault_class="disk full during a checkpoint save (orbax on a full tmpfs)",
        trials=1, ok=1, lost="none (the previous step stays sealed and restores bit-equal)",
        test="tests/reliability/test_disk_full.py::test_checkpoint_save_on_a_full_disk",
        detail="ok = one-line DiskFullError and the previous checkpoint intact",
    ))


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.mark.skipif(not FULL, reason="full run only (three training processes)")
def test_training_on_a_full_disk_then_resume(small_cache, reference_run, tmpfs, report):
    """Kill after step 4, fill the disk, resume (fails cleanly), free space, resume: equals the reference."""
    fs = tmpfs(16 << 20)
    run = fs / "run"
    cmd = [sys.executable, "-m", "iga_jax.cli", "train", "--config", "tiny", "--cache", str(small_cache), "--workdir", str(run),
           *CACHE_OVERRIDES, *TRAIN_OVERRIDES, *REF_OVERRIDES]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "IGA_FAULT_KILL_AFTER_STEP": "4"}, timeout=600)
    assert r.returncode == -9, r.stderr[-2000:]
    ballast = fill(fs, leave=16384)
    r = subprocess.run([*cmd, "--resume"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == DiskFullError.exit_code, r.stderr[-3000:]
    # orbax's and tensorboardX's writer threads fail on the full disk too; their tracebacks are folded
    # into the CLI's verdict (train/writers.py), so stderr is exactly the one `iga train: error:` line.
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("iga train: error: disk full"), r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    last = lines[0]
    from iga_jax.train.checkpoint import check_seal

    assert check_seal(run / "checkpoints" / "4")
    ballast.unlink()
    r = subprocess.run([*cmd, "--resume"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert losses(run) == losses(reference_run)
    assert params_digest(run) == params_digest(reference_run)
    report.add(Row(
        key="disk-full-training", section="4",
        fault_class="disk full during training (`iga train --resume` on a full tmpfs), then space freed and `--resume` again; "
        "stderr is exactly one line (orbax's and tensorboardX's writer-thread tracebacks folded into it)",
        trials=1, ok=1, lost="none (the final params and loss log equal an uninterrupted run's)",
        test="tests/reliability/test_disk_full.py::test_training_on_a_full_disk_then_resume",
        detail=f"stderr, its one line: {last[:300]}",
    ))
