"""grain pipelines over a feature cache.

Training: a seeded per-epoch shuffle of sample *indices*, repeated forever, cut into global
batches; each process then keeps its own contiguous slice of every global batch and reads only
those samples (memmap). All processes therefore share one iterator state, and a run on N
processes sees exactly the global batches of a run on one (tests/test_scaling.py). The
iterator's `get_state()` goes into every checkpoint, so a resumed run continues with the exact
next batch (tests/test_resume.py).

Memory: a MapDataset iterated as is gets grain's default ReadOptions, 16 threads and a
500-element prefetch buffer: at batch 16 of 24x24x432 features that is up to 500 fp32 batches
of 16 MB read ahead (`iga train --config demo` peaked at 9.9-10.7 GB RSS, 9 GB of it anonymous),
and the evaluation split read whole. Both pipelines here read ahead `PREFETCH` batches on
`THREADS` threads instead, so memory is a few batches whatever the cache size; the features
themselves stay in the page cache (memmap). docs/BENCHMARKS.md has the RSS before and after;
tests/test_loader.py counts the samples read ahead.
The iterator state (`{"next_index": n}`) does not depend on these options, so checkpoints of
older runs resume unchanged.

Loading runs in-process: on 2 cores, worker processes were slower than the main thread, and
the loader is already far faster than a train step (docs/BENCHMARKS.md).
"""

from __future__ import annotations

from typing import Any

import grain
import numpy as np

from iga_jax.cache import FeatureCache
from iga_jax.errors import CacheError

THREADS = 1  # one reader thread overlaps I/O with the train step; more only contend for the 2 cores
PREFETCH = 2  # batches read ahead
READ_OPTIONS = grain.ReadOptions(num_threads=THREADS, prefetch_buffer_size=PREFETCH)


class CacheSource:
    """The samples of one split, by position in the split (repr-stable for grain's iterator state)."""

    def __init__(self, cache: FeatureCache, split: str):
        self.cache = cache
        self.split = split
        self._idx = cache.indices(split)
        if len(self._idx) == 0:
            raise CacheError(f"{cache.root}: split {split!r} is empty (splits: {cache.manifest.get('splits')})")

    def __len__(self) -> int:
        return len(self._idx)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.cache[self._idx[i]]

    def take(self, positions: np.ndarray) -> dict[str, np.ndarray]:
        """The samples at `positions` of the split, stacked (one read per shard and field)."""
        return self.cache.take(self._idx[np.asarray(positions, np.int64)])

    def __repr__(self) -> str:
        return f"CacheSource({str(self.cache.root)!r}, {self.split!r}, n={len(self)})"


def to_float32(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """fp16 features and maps -> fp32 (the model computes in fp32); region stays boolean."""
    return {
        "vision": batch["vision"].astype(np.float32),
        "text": batch["text"].astype(np.float32),
        "target": batch["target"].astype(np.float32),
        "region": batch["region"].astype(bool),
    }


class _Gather:
    """The per-process slice [lo, hi) of a batch of split positions, read from the cache (repr-stable for grain)."""

    def __init__(self, source: CacheSource, lo: int | None = None, hi: int | None = None):
        self.source, self.lo, self.hi = source, lo, hi

    def __call__(self, positions: np.ndarray) -> dict[str, np.ndarray]:
        return to_float32(self.source.take(np.asarray(positions)[self.lo : self.hi]))

    def __repr__(self) -> str:
        return f"_Gather({self.source!r}, {self.lo}, {self.hi})"


def train_dataset(
    cache: FeatureCache,
    split: str,
    batch_size: int,
    seed: int,
    process_index: int = 0,
    process_count: int = 1,
) -> grain.IterDataset:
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
        .to_iter_dataset(READ_OPTIONS)
    )


def eval_batches(cache: FeatureCache, split: str, batch_size: int) -> Any:
    """Every sample of `split` once, in cache order, in batches (the last one may be smaller)."""
    source = CacheSource(cache, split)
    return (
        grain.MapDataset.range(len(source))
        .batch(batch_size, drop_remainder=False)
        .map(_Gather(source))
        .to_iter_dataset(READ_OPTIONS)
    )
