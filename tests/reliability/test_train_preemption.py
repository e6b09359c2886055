"""1. Training pre-emption: SIGKILL the trainer at random points (inside checkpoint saves too),
resume each time, and end with exactly the params and loss log of an uninterrupted run.

Kinds of kill, all real SIGKILLs of an `iga train` process:
  write  IGA_FAULT_KILL_IN_SAVE=STEP:write, while orbax writes a step (async commit in flight)
  seal   IGA_FAULT_KILL_IN_SAVE=STEP:seal, after orbax committed a step, before its seal
  step   from outside, a random few ms after metrics.jsonl shows a randomly chosen step
  time   from outside, at a random time after start (start-up, restore, compile or training)
After every kill no step on disk may be sealed-but-wrong, and the step a resume would take is
the newest sealed one: a half-written step is never picked up.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import ROOT
from tests.reliability.conftest import (
    CACHE_OVERRIDES,
    REF_CKPT,
    REF_OVERRIDES,
    REF_STEPS,
    TRAIN_OVERRIDES,
    losses,
    params_digest,
)
from tests.reliability.report import FULL, Row

STEPS, CKPT = REF_STEPS, REF_CKPT
PLAN = ["write", "seal", "step", "write", "time", "seal", "step", "write", "seal", "step", "time", "write"] if FULL else ["write"]
OVERRIDES = [*CACHE_OVERRIDES, *TRAIN_OVERRIDES, *REF_OVERRIDES]


def _cmd(cache: Path, workdir: Path, resume: bool) -> list[str]:
    return [sys.executable, "-m", "iga_jax.cli", "train", "--config", "tiny", "--cache", str(cache), "--workdir", str(workdir),
            *OVERRIDES, *(["--resume"] if resume else [])]


def _max_step(run: Path) -> int:
    rows = losses(run)
    return max((s for s, _ in rows), default=0)


def _disk_state(run: Path) -> tuple[int, int, int]:
    """(newest sealed step or 0, unsealed step dirs, orbax tmp dirs); raises if a seal is wrong."""
    from iga_jax.train.checkpoint import check_seal

    ck = run / "checkpoints"
    if not ck.is_dir():
        return 0, 0, 0
    sealed, unsealed, tmp = [], 0, 0
    for d in ck.iterdir():
        if d.name.isdigit():
            if check_seal(d):  # CheckpointError here would mean pre-emption corrupted a committed step
                sealed.append(int(d.name))
            else:
                unsealed += 1
        elif "tmp" in d.name:
            tmp += 1
    return max(sealed, default=0), unsealed, tmp


def _resume_point(run: Path) -> int:
    from iga_jax.train.checkpoint import Checkpointer
    from iga_jax.train.evaluate import load_run

    if not (run / "checkpoints").is_dir() or not Checkpointer(run / "checkpoints", read_only=True).steps():
        return 0
    try:
        return load_run(run)[2]
    except Exception as e:  # noqa: BLE001 - "no complete checkpoint" is a valid state after an early kill
        if "no complete checkpoint" in str(e):
            return 0
        raise


def _run_killed(kind: str, cache: Path, run: Path, resume: bool, rng: random.Random) -> tuple[int, str]:
    """Start a training process, kill it as `kind` says; (returncode, what was aimed at)."""
    sealed = _disk_state(run)[0]
    env = {**os.environ}
    aim = ""
    if kind in ("write", "seal"):
        lo = sealed + 2 * CKPT
        hi = min(sealed + 4 * CKPT, STEPS - CKPT)
        step = rng.randrange(lo, hi + 1, CKPT) if hi >= lo else STEPS - CKPT
        env["IGA_FAULT_KILL_IN_SAVE"] = f"{step}:{kind}"
        aim = f"step {step}"
    p = subprocess.Popen(_cmd(cache, run, resume), env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        if kind == "step":
            target = rng.randint(sealed + 1, min(sealed + 6, STEPS - 1))
            aim = f"after step {target}"
            while p.poll() is None and _max_step(run) < target:
                time.sleep(0.005)
            time.sleep(rng.uniform(0, 0.02))
            p.send_signal(signal.SIGKILL)
        elif kind == "time":
            delay = rng.uniform(1.0, 12.0)
            aim = f"at {delay:.1f} s"
            try:
                p.wait(delay)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGKILL)
        _, err = p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode in (0, -signal.SIGKILL), (kind, p.returncode, err.decode()[-2000:])
    return p.returncode, aim


@pytest.mark.slow
def test_sigkill_anywhere_then_resume_equals_uninterrupted(small_cache, reference_run, tmp_path, report):
    rng = random.Random(1234)
    run = tmp_path / "cut"
    kills, half_written_seen, redone, aims = 0, 0, 0, []
    for i, kind in enumerate(PLAN):
        rc, aim = _run_killed(kind, small_cache, run, resume=i > 0 and (run / "config.json").exists(), rng=rng)
        reached = _max_step(run)
        if rc == 0:  # the process finished before the kill landed: nothing to recover from
            aims.append(f"{kind} {aim}: finished first")
            break
        kills += 1
        sealed, unsealed, tmp = _disk_state(run)
        half_written_seen += unsealed + tmp
        point = _resume_point(run)
        # The step a resume takes is the newest *sealed* one, never a half-written one.
        assert point == sealed, (kind, aim, point, sealed)
        redone += max(reached - point, 0)
        aims.append(f"{kind} {aim}")
    r = subprocess.run(_cmd(small_cache, run, resume=(run / "config.json").exists()), cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert kills >= (10 if FULL else 1), aims

    assert losses(run) == losses(reference_run) and len(losses(run)) == STEPS
    assert params_digest(run) == params_digest(reference_run)
    report.add(Row(
        key="train-preemption", section="1", fault_class="training pre-emption: SIGKILL of `iga train` (in saves: "
        f"{sum(k in ('write', 'seal') for k in PLAN[:kills])}), then `--resume`",
        trials=kills, ok=kills, lost="none (final params and loss log bit-equal to an uninterrupted run)",
        test="tests/reliability/test_train_preemption.py::test_sigkill_anywhere_then_resume_equals_uninterrupted",
        detail=f"{STEPS} steps, checkpoint every {CKPT}; {half_written_seen} half-written steps left on disk by kills, 0 picked up; "
        f"{redone} steps recomputed in all",
    ))


def test_unsealed_newest_step_is_skipped_then_removed(reference_run, tmp_path):
    """The state a kill between orbax's commit and the seal leaves: restore takes the older step."""
    import shutil

    from iga_jax.train.checkpoint import SEAL, Checkpointer
    from iga_jax.train.evaluate import load_run

    run = tmp_path / "run"
    shutil.copytree(reference_run, run)
    ck = Checkpointer(run / "checkpoints", read_only=True)
    newest, older = ck.steps()[-1], ck.steps()[-2]
    (run / "checkpoints" / str(newest) / SEAL).unlink()
    assert load_run(run)[2] == older  # read-only: skipped, left in place
    assert (run / "checkpoints" / str(newest)).is_dir()
    cfg, model, _ = load_run(reference_run)
    from flax import nnx

    writable = Checkpointer(run / "checkpoints")
    like = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    step, _ = writable.restore_params(like)
    assert step == older
    assert not (run / "checkpoints" / str(newest)).exists() and newest not in writable.steps()
    writable.close()
