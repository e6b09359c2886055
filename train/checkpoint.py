"""The one place that talks to orbax.

A checkpoint step holds four items:
  params  the model's nnx.Param state as a pure dict: all that inference and export need
  opt     the optimizer state (Adam moments, step count)
  data    the grain iterator state (JSON), so resume continues with the exact next batch
  meta    step, loss and wall time (JSON)

orbax writes each step to a temporary directory and renames it when complete, so a SIGKILL
mid-save leaves a `*.orbax-checkpoint-tmp*` directory that restore ignores. A step directory
that has its final name but cannot be read is skipped: `restore` walks from the newest step to
the oldest and takes the first that restores (docs/DESIGN.md).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)


def _abstract(tree: Any) -> Any:
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


class Checkpointer:
    def __init__(self, directory: str | Path, keep: int = 3, async_save: bool = True, read_only: bool = False):
        self.directory = Path(directory).absolute()
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                preservation_policy=ocp.checkpoint_managers.LatestN(keep),
                create=not read_only,
                read_only=read_only,
                enable_async_checkpointing=async_save,
            ),
        )

    def save(self, step: int, *, params: Any, opt: Any, data: dict, meta: dict) -> None:
        self.manager.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(params),
                opt=ocp.args.StandardSave(opt),
                data=ocp.args.JsonSave(data),
                meta=ocp.args.JsonSave(meta),
            ),
        )

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def restore(self, params_like: Any, opt_like: Any) -> tuple[int, Any, Any, dict, dict] | None:
        """(step, params, opt, data, meta) of the newest readable step, or None if there is none."""
        for step in reversed(self.steps()):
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
            except Exception as e:  # noqa: BLE001 - any unreadable step falls back to the previous one
                log.warning("checkpoint step %d in %s is unreadable (%s); trying an older one", step, self.directory, e)
                continue
            return step, r.params, r.opt, r.data, r.meta
        return None

    def restore_params(self, params_like: Any, step: int | None = None) -> tuple[int, Any]:
        """Only the inference params (no optimizer state), newest readable step by default."""
        steps = [step] if step is not None else list(reversed(self.steps()))
        for s in steps:
            try:
                r = self.manager.restore(s, args=ocp.args.Composite(params=ocp.args.StandardRestore(_abstract(params_like))))
            except Exception as e:  # noqa: BLE001
                log.warning("checkpoint step %d in %s is unreadable (%s)", s, self.directory, e)
                continue
            return s, r.params
        from iga_jax.errors import RunDirError

        raise RunDirError(f"{self.directory}: no readable checkpoint")

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
