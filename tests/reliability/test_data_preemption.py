"""2. Dataset-generation pre-emption: SIGKILL `iga data synth` at random times, rerun it.

After the rerun, `iga data validate` finds no problem, every scene is there once, and every file
is byte-identical to an uninterrupted run's (scene i is drawn from (seed, i), and scene folders
are renamed into place when complete, so a kill leaves whole scenes or none).
"""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from iga_jax import io
from tests.conftest import ROOT
from tests.reliability.report import Row, size

SCENES = 10
ARGS = ["--scenes", str(SCENES), "--size", "96x72", "--workers", "1", "--seed", "3"]


def synth_cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "iga_jax.cli", "data", "synth", "--out", str(out), *ARGS]


def tree_hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): io.sha256_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


def test_kill_data_synth_then_rerun(tmp_path, report):
    ref = tmp_path / "ref"
    t0 = time.perf_counter()
    r = subprocess.run(synth_cmd(ref), cwd=ROOT, capture_output=True, text=True, timeout=600)
    full_time = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    expected = tree_hashes(ref)
    rng = random.Random(11)
    kills = 0
    trials = size(1, 16)
    for t in range(trials):
        # The whole run is ~0.6 s, and the reference run (cold caches, a loaded machine) can take
        # twice as long as the trials: a trial whose runs all finish before their kill time is
        # redone with the kill times halved, so that each trial kills at least once.
        for attempt, scale in enumerate((1.0, 0.5, 0.25, 0.125)):
            out = tmp_path / f"t{t}-{attempt}"
            trial_kills = 0
            for _ in range(2):  # up to two kills per trial, then a clean rerun
                p = subprocess.Popen(synth_cmd(out), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                try:
                    p.wait(scale * rng.uniform(0.3, full_time))
                except subprocess.TimeoutExpired:
                    p.send_signal(signal.SIGKILL)
                _, err = p.communicate(timeout=600)
                assert p.returncode in (0, -signal.SIGKILL), err.decode()[-2000:]
                trial_kills += p.returncode == -signal.SIGKILL
            r = subprocess.run(synth_cmd(out), cwd=ROOT, capture_output=True, text=True, timeout=600)
            assert r.returncode == 0, r.stderr[-2000:]
            v = subprocess.run([sys.executable, "-m", "iga_jax.cli", "data", "validate", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
            assert v.returncode == 0, v.stderr[-2000:]
            got = tree_hashes(out)
            assert got == expected, sorted(set(got) ^ set(expected))[:10] or [k for k in got if got[k] != expected[k]][:10]
            kills += trial_kills
            if trial_kills:
                break
    assert kills >= trials  # every trial killed at least one run
    report.add(Row(
        key="data-synth-preemption", section="2",
        fault_class=f"dataset generation pre-emption: SIGKILL of `iga data synth` ({SCENES} scenes) at random times, then rerun",
        trials=kills, ok=kills, lost="none (validate passes; every file byte-identical to an uninterrupted run)",
        test="tests/reliability/test_data_preemption.py::test_kill_data_synth_then_rerun",
        detail=f"{trials} runs with up to 2 kills each",
    ))
