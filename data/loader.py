"""grain pipelines over a feature cache.

Training: a seeded per-epoch shuffle of sample *indices*, repeated forever, cut into global
batches; each process then keeps its own contiguous slice of every global batch and reads only
those samples (memmap). All processes therefore share one iterator state, and a run on N
processes sees exactly the global batches of a run on one (tests/test_scaling.py). The
iterator's `get_state()` goes into every checkpoint, so a resumed run continues with the exact
next batch (tests/test_resume.py).

Loading runs in-process: on 2 cores, worker processes were slower than the main thread, and
the loader is already far faster than a train step (docs/BENCHMARKS.md).
"""

from __future__ import annotations

from typing import Any

import grain
import numpy as np

from iga_jax.errors import CacheError
from iga_jax.features import CacheSource, FeatureCache


def to_float32(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """fp16 features and maps -> fp32 (the model computes in fp32); region stays boolean."""
    return {
        "vision": batch["vision"].astype(np.float32),
        "text": batch["text"].astype(np.float32),
        "target": batch["target"].astype(np.float32),
        "region": batch["region"].astype(bool),
    }


def gather(source: CacheSource, indices: np.ndarray) -> dict[str, np.ndarray]:
    """Read the samples at `indices` and stack them into a batch."""
    samples = [source[int(i)] for i in indices]
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


class _Gather:
    """The per-process slice of a global batch of indices, read from the cache (repr-stable for grain)."""

    def __init__(self, source: CacheSource, lo: int, hi: int):
        self.source, self.lo, self.hi = source, lo, hi

    def __call__(self, indices: np.ndarray) -> dict[str, np.ndarray]:
        return to_float32(gather(self.source, indices[self.lo : self.hi]))

    def __repr__(self) -> str:
        return f"_Gather({self.source!r}, {self.lo}, {self.hi})"


def train_dataset(
    cache: FeatureCache,
    split: str,
    batch_size: int,
    seed: int,
    process_index: int = 0,
    process_count: int = 1,
) -> grain.MapDataset:
    """Global batches of `batch_size`, reshuffled every epoch; this process's slice of each."""
    source = CacheSource(cache, split)
    if len(source) < batch_size:
        raise CacheError(f"{cache.root}: split {split!r} has {len(source)} samples, fewer than train.batch_size={batch_size}")
    if batch_size % process_count:
        raise CacheError(f"train.batch_size={batch_size} is not divisible by the {process_count} processes")
    local = batch_size // process_count
    return (
        grain.MapDataset.range(len(source))
        .seed(seed)
        .shuffle()
        .repeat(None)
        .batch(batch_size, drop_remainder=True)
        .map(_Gather(source, process_index * local, (process_index + 1) * local))
    )


def eval_batches(cache: FeatureCache, split: str, batch_size: int) -> Any:
    """Every sample of `split` once, in cache order, in batches (the last one may be smaller)."""
    source = CacheSource(cache, split)
    return grain.MapDataset.source(source).batch(batch_size, drop_remainder=False).map(to_float32)
