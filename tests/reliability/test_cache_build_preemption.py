"""2. Cache-build pre-emption: SIGKILL a real `iga cache build` (random OWL-ViT, real MiniLM) at
random points, rerun it; `verify` passes, the sample count is exact, no sample is duplicated, and
every sample equals an uninterrupted build's.

Kills: IGA_FAULT_KILL_AFTER_SAMPLES=k (data/cache_build.py; mid-shard, so pending samples die)
and SIGKILLs from outside at random times (start-up, encoder loading, encoding, shard writes).
Full run only: each build is a fresh process loading torch and the encoders; `make test` has
one such kill in tests/test_cache_build.py and the write-level kills of test_cache_preemption.py.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from iga_jax.cache import FeatureCache
from tests.conftest import ROOT
from tests.reliability.report import FULL, Row

pytestmark = pytest.mark.skipif(not FULL, reason="full run only (a dozen processes loading torch); make test: tests/test_cache_build.py")


def _samples(root: Path) -> dict[str, dict[str, np.ndarray]]:
    c = FeatureCache(root)
    ids = c.sample_ids()
    assert len(set(ids)) == len(ids), "duplicate sample ids"
    return {sid: c[i] for i, sid in enumerate(ids)}


def test_kill_cache_build_then_rerun(tmp_path, report):
    from tests.test_cache_build import TINY, make_dataset

    dataset = make_dataset(tmp_path / "data", n_images=8, per_image=2)
    env = {**os.environ, "IGA_HOME": str(tmp_path / "iga_home")}

    def cmd(out: Path) -> list[str]:
        return [sys.executable, "-m", "iga_jax.cli", "cache", "build", *TINY, "--data", str(dataset), "--out", str(out),
                "--vision", "owlvit-random:tiny", "--text", "minilm", "--batch", "2", "data.shard_size=3"]

    t0 = time.perf_counter()
    r = subprocess.run(cmd(tmp_path / "ref"), cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    build_time = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    ref = _samples(tmp_path / "ref")
    n = len(ref)
    rng = random.Random(21)
    out = tmp_path / "cut"
    kills, aims = 0, []
    for i in range(8):
        e = dict(env)
        p = subprocess.Popen(cmd(out), cwd=ROOT, env=e if i % 2 else {**e, "IGA_FAULT_KILL_AFTER_SAMPLES": str(rng.randint(1, 4))},
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if i % 2:
            delay = rng.uniform(2.0, build_time)
            try:
                p.wait(delay)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGKILL)
            aims.append(f"at {delay:.1f} s")
        else:
            aims.append("after k samples")
        _, err = p.communicate(timeout=900)
        assert p.returncode in (0, -signal.SIGKILL), err.decode()[-3000:]
        if p.returncode == 0:
            break
        kills += 1
        if (out / "manifest.json").exists():
            FeatureCache(out).verify()  # what a kill leaves is a valid cache of whole shards
    r = subprocess.run(cmd(out), cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    v = subprocess.run([sys.executable, "-m", "iga_jax.cli", "cache", "verify", str(out)], cwd=ROOT, env=env, capture_output=True, text=True)
    assert v.returncode == 0, v.stderr
    got = _samples(out)
    assert FeatureCache(out).count == n and set(got) == set(ref)
    worst = {"vision": 0.0, "text": 0.0}
    for sid, s in ref.items():
        for k in ("target", "region"):
            np.testing.assert_array_equal(got[sid][k], s[k], err_msg=f"{sid} {k}")
        for k in worst:
            worst[k] = max(worst[k], float(np.abs(got[sid][k].astype(np.float32) - s[k].astype(np.float32)).max()))
    # A resumed build batches the remaining images and new instructions differently, and the
    # encoders' CPU kernels are not bit-stable across batch compositions: float rounding only.
    assert worst["vision"] <= 1e-2 and worst["text"] <= 1e-5, worst
    assert kills >= 4, aims
    report.add(Row(
        key="cache-build-preemption", section="2",
        fault_class="cache build pre-emption: SIGKILL of `iga cache build` (random OWL-ViT + MiniLM) mid-shard "
        "(IGA_FAULT_KILL_AFTER_SAMPLES) and at random times, then rerun",
        trials=kills, ok=kills,
        lost=f"none ({n} samples, verify passes, no duplicates; maps and regions bit-equal, features within float rounding: "
        f"vision {worst['vision']:.1e}, text {worst['text']:.1e})",
        test="tests/reliability/test_cache_build_preemption.py::test_kill_cache_build_then_rerun",
        detail="kills: " + ", ".join(aims[:kills]),
    ))
