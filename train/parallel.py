"""Data parallelism on JAX's own runtime: one mesh axis "data" over every device of every process.

Params and optimizer state are replicated; each batch is sharded along its first axis, each
process contributing its local slice (data/loader.py). XLA inserts the gradient all-reduce.
With a single device all of this is skipped, so the one-CPU path is unchanged.

Multi-process runs call `initialize` first (jax.distributed: gloo collectives on CPU, NCCL on
GPU); see docs/SCALING.md.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def initialize(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """jax.distributed.initialize when asked for (explicitly, or by a SLURM/K8s environment)."""
    if coordinator or num_processes:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def make_mesh() -> Mesh | None:
    devices = jax.devices()
    return Mesh(np.array(devices), ("data",)) if len(devices) > 1 else None


def replicate(obj: nnx.Module | nnx.Optimizer, mesh: Mesh | None) -> None:
    if mesh is not None:
        state = nnx.state(obj)
        nnx.update(obj, jax.device_put(state, NamedSharding(mesh, PartitionSpec())))


def shard_batch(batch: dict[str, np.ndarray], mesh: Mesh | None) -> dict[str, Any]:
    """This process's slice of a global batch -> global arrays sharded along the batch axis."""
    if mesh is None:
        return batch
    sharding = NamedSharding(mesh, PartitionSpec("data"))
    return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}


def local_model(model: nnx.Module, mesh: Mesh | None) -> nnx.Module:
    """A copy of a replicated model on this process's first device (for evaluation)."""
    if mesh is None:
        return model
    graphdef, state = nnx.split(model)
    state = jax.tree.map(lambda a: np.asarray(a.addressable_data(0)) if isinstance(a, jax.Array) else a, state)
    return nnx.merge(graphdef, state)


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
