"""The one place that talks to orbax.

A checkpoint step holds four items:
  params  the model's nnx.Param state as a pure dict: all that inference and export need
  opt     the optimizer state (Adam moments, step count)
  data    the grain iterator state (JSON), so resume continues with the exact next batch
  meta    step, loss and wall time (JSON)

orbax writes each step to a temporary directory and renames it when complete, so a SIGKILL
mid-save leaves a `*.orbax-checkpoint-tmp*` directory that restore ignores.

orbax keeps no hashes of its own, so once orbax has committed a step this wrapper seals it: it
writes `<step>/iga_sha256.json` (atomically) with the size and sha256 of every file in the step.
The seal is the commit point:
  - a step without a seal is an interrupted save (killed between orbax's commit and the seal):
    `restore` skips it, walks from the newest step to the oldest, and takes the first sealed one;
    a writable Checkpointer then deletes the unsealed steps, so the resumed run can save them again;
  - a sealed step whose files differ from the seal (a flipped byte, a truncation, a deleted file)
    is corruption, not pre-emption: `restore` raises CheckpointError naming the step and the file,
    and the run refuses to start rather than silently going back to an older step.
tests/reliability/ kills the trainer during saves and corrupts sealed steps to check both.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from iga_jax import io
from iga_jax.errors import CheckpointError, RunDirError
from iga_jax.train import writers

log = logging.getLogger(__name__)

SEAL = "iga_sha256.json"
# Fault injection for tests/reliability: SIGKILL this process in the middle of saving a step.
# "STEP:write" kills while orbax is writing the step (async commit in flight); "STEP:seal" kills
# after orbax committed the step and before its seal is written.
_KILL_IN_SAVE = "IGA_FAULT_KILL_IN_SAVE"


def _fault(step: int, phase: str) -> None:
    if os.environ.get(_KILL_IN_SAVE) == f"{step}:{phase}":
        os.kill(os.getpid(), signal.SIGKILL)


def _hash_tree(root: Path) -> dict[str, dict[str, Any]]:
    """{relative path: {sha256, bytes}} of every file under `root` except the seal itself."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != SEAL:
            out[p.relative_to(root).as_posix()] = io.file_entry(p)
    return out


def check_seal(step_dir: Path) -> bool:
    """False if the step has no seal (an interrupted save); raises CheckpointError if it differs."""
    seal = step_dir / SEAL
    if not seal.exists():
        return False
    try:
        sealed = json.loads(seal.read_text())
        files, step = sealed["files"], sealed["step"]
        infos = [(str(rel), {"bytes": int(info["bytes"]), "sha256": str(info["sha256"])}) for rel, info in files.items()]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, AttributeError, ValueError) as e:
        raise CheckpointError(f"{seal}: unreadable seal ({type(e).__name__}: {e}); the checkpoint cannot be trusted") from None
    if str(step) != step_dir.name or not infos:
        raise CheckpointError(f"{seal}: the seal is for step {step!r} with {len(infos)} files, not for this step directory")
    for rel, entry in infos:
        io.verify_entry(step_dir / rel, entry, CheckpointError, f"checkpoint {step_dir}", rel, recorded="the seal says",
                        fix="; the checkpoint is corrupt: delete this step directory to resume from the previous one")
    return True


class _ReadOnlyNotice(logging.Filter):
    """orbax warns "Given directory is read only" on every read-only open; `iga eval` opens read-only
    on purpose, and a user reads the warning as a problem."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Given directory is read only")


def _quiet_read_only_notice() -> None:
    absl_log = logging.getLogger("absl")
    if not any(isinstance(f, _ReadOnlyNotice) for f in absl_log.filters):
        absl_log.addFilter(_ReadOnlyNotice())


def _abstract(tree: Any) -> Any:
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


class Checkpointer:
    def __init__(self, directory: str | Path, keep: int = 3, async_save: bool = True, read_only: bool = False):
        self.directory = Path(directory).absolute()
        self.read_only = read_only
        self._unsealed: list[int] = []  # saved by this process, not yet sealed
        writers.quiet_writer_threads()  # orbax's threads log their own tracebacks on a full disk
        if read_only:
            _quiet_read_only_notice()
        with io.no_space_as_error(self.directory, "creating the checkpoint directory"):
            self.manager = ocp.CheckpointManager(
                self.directory,
                options=ocp.CheckpointManagerOptions(
                    preservation_policy=ocp.checkpoint_managers.LatestN(keep),
                    create=not read_only,
                    read_only=read_only,
                    save_interval_steps=0 if read_only else 1,  # what orbax would set, with a warning, for read_only
                    enable_async_checkpointing=async_save,
                ),
            )

    def step_dir(self, step: int) -> Path:
        return self.directory / str(step)

    def save(self, step: int, *, params: Any, opt: Any, data: dict, meta: dict) -> None:
        self._seal()  # orbax would wait for the previous async save here anyway
        with io.no_space_as_error(self.step_dir(step), "saving checkpoint"):
            self.manager.save(
                step,
                args=ocp.args.Composite(
                    params=ocp.args.StandardSave(params),
                    opt=ocp.args.StandardSave(opt),
                    data=ocp.args.JsonSave(data),
                    meta=ocp.args.JsonSave(meta),
                ),
            )
        self._unsealed.append(step)
        _fault(step, "write")

    def _seal(self) -> None:
        """Wait for orbax to commit this process's saves, then seal each committed step."""
        if not self._unsealed:
            return
        steps, self._unsealed = self._unsealed, []
        with io.no_space_as_error(self.step_dir(steps[-1]), "saving checkpoint"):
            self.manager.wait_until_finished()
            for step in steps:
                d = self.step_dir(step)
                if d.is_dir():  # a keep-N policy may already have deleted an old one
                    _fault(step, "seal")
                    if jax.process_index() == 0:
                        io.atomic_write_json(d / SEAL, {"step": step, "files": _hash_tree(d)})

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def _sealed_steps_newest_first(self) -> list[int]:
        """Sealed steps, newest first; unsealed ones are logged (and deleted when writable)."""
        out, unsealed = [], []
        for step in reversed(self.steps()):
            (out if check_seal(self.step_dir(step)) else unsealed).append(step)
        for step in unsealed:
            log.warning("checkpoint step %d in %s was never sealed (interrupted save); skipping it", step, self.directory)
            if not self.read_only and jax.process_index() == 0:
                shutil.rmtree(self.step_dir(step), ignore_errors=True)
        if unsealed and not self.read_only:
            self.manager.reload()
        return out

    def restore(self, params_like: Any, opt_like: Any) -> tuple[int, Any, Any, dict, dict] | None:
        """(step, params, opt, data, meta) of the newest sealed step, or None if there is none.

        Raises CheckpointError if a sealed step does not match its seal or cannot be read.
        """
        for step in self._sealed_steps_newest_first():
            try:
                r = self.manager.restore(
                    step,
                    args=ocp.args.Composite(
                        params=ocp.args.StandardRestore(_abstract(params_like)),
                        opt=ocp.args.StandardRestore(_abstract(opt_like)),
                        data=ocp.args.JsonRestore(),
                        meta=ocp.args.JsonRestore(),
                    ),
                )
            except Exception as e:  # noqa: BLE001 - sealed and hash-checked, yet unreadable: a foreign or incompatible step
                raise CheckpointError(f"checkpoint {self.step_dir(step)}: matches its seal but cannot be restored ({type(e).__name__}: {e})") from None
            return step, r.params, r.opt, r.data, r.meta
        return None

    def restore_params(self, params_like: Any, step: int | None = None) -> tuple[int, Any]:
        """Only the inference params (no optimizer state), newest sealed step by default."""
        if step is not None:
            if step not in self.steps():
                raise RunDirError(f"{self.directory}: no checkpoint step {step} (steps: {self.steps()})")
            if not check_seal(self.step_dir(step)):
                raise CheckpointError(f"checkpoint {self.step_dir(step)}: the save was interrupted (no {SEAL})")
            steps = [step]
        else:
            steps = self._sealed_steps_newest_first()
        for s in steps:
            try:
                r = self.manager.restore(s, args=ocp.args.Composite(params=ocp.args.StandardRestore(_abstract(params_like))))
            except Exception as e:  # noqa: BLE001
                raise CheckpointError(f"checkpoint {self.step_dir(s)}: matches its seal but cannot be restored ({type(e).__name__}: {e})") from None
            return s, r.params
        raise RunDirError(f"{self.directory}: no complete checkpoint (every step's save was interrupted)")

    def wait(self) -> None:
        self._seal()

    def close(self) -> None:
        try:
            self._seal()
        finally:
            self.manager.close()
