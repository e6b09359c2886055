"""2. Cache-build pre-emption: SIGKILL a cache build before or after any of its file writes, rerun.

The kill points are exhaustive in the full run: every write a build makes (each .npy of a shard,
the text table, the shard-directory rename, the manifest), killed just before and just after.
After each kill the cache on disk must open and verify (an interrupted build leaves a valid cache
of its committed shards); after the rerun, `verify` passes, the sample count is exact, there are
no duplicates, and every sample equals the one an uninterrupted build wrote.
"""

from __future__ import annotations

import hashlib
import random
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from iga_jax.cache import FeatureCache
from tests.conftest import ROOT
from tests.reliability.report import FULL, Row, size

N = 30


def _build(out: Path, kill_at: int = 0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tests.reliability._cache_child", str(out), str(N), str(kill_at)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)


def _content(root: Path) -> dict[str, str]:
    """sample_id -> sha256 of everything the trainer reads for that sample (and its split)."""
    c = FeatureCache(root)
    ids, splits = c.sample_ids(), c.meta("split")
    out = {}
    for i, sid in enumerate(ids):
        s = c[i]
        h = hashlib.sha256(str(splits[i]).encode())
        for k in ("vision", "text", "target", "region"):
            h.update(np.ascontiguousarray(s[k]).tobytes())
        out[sid] = h.hexdigest()
    assert len(out) == len(ids), "duplicate sample ids"
    return out


def test_kill_at_any_write_then_rerun(tmp_path, report):
    ref = tmp_path / "ref"
    r = _build(ref)
    assert r.returncode == 0, r.stderr
    writes = int(r.stdout.strip())
    expected = _content(ref)
    assert len(expected) == N

    rng = random.Random(7)
    points = [k for k in range(1, writes + 1) for k in (k, -k)]
    if FULL:
        trials = [[p] for p in points] + [rng.sample(points, 3) for _ in range(30)]  # every point, then chains of 3
    else:
        trials = [[p] for p in rng.sample(points, size(6, 0))]
    kills = valid_after_kill = 0
    for t, chain in enumerate(trials):
        out = tmp_path / f"t{t}"
        for k in chain:
            r = _build(out, k)
            if r.returncode == 0:  # a later write index than this (resumed) build makes
                continue
            assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
            kills += 1
            if (out / "manifest.json").exists():
                c = FeatureCache(out)  # raises CacheError if the kill broke the committed state
                c.verify()
                assert c.count <= N and len(set(c.sample_ids())) == c.count
            valid_after_kill += 1
        r = _build(out)
        assert r.returncode == 0, (chain, r.stderr[-2000:])
        info = FeatureCache(out).verify()
        assert info["samples"] == N, (chain, info)
        assert _content(out) == expected, chain
    report.add(Row(
        key="cache-preemption-writes", section="2",
        fault_class="cache build pre-emption: SIGKILL just before / after each file write of a CacheWriter build "
        f"({writes} writes; every one in the full run, then chains of 3), then rerun",
        trials=kills, ok=valid_after_kill,
        lost="none (after the rerun: verify passes, exact count, no duplicates, every sample equal to an uninterrupted build)",
        test="tests/reliability/test_cache_preemption.py::test_kill_at_any_write_then_rerun",
        detail=f"{len(trials)} builds of {N} samples in shards of 4; ok = the cache left by the kill opened and verified",
    ))
