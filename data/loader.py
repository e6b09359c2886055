"""grain pipelines over a feature cache.

Training: seeded per-epoch shuffle, infinite repeat, fixed-size batches, fp16 -> fp32. The
iterator's `get_state()` goes into every checkpoint, so a resumed run sees exactly the batches
an uninterrupted run would have seen (tests/test_resume.py).

Loading runs in-process: on 2 cores, worker processes were slower than the main thread and the
loader is already >10x faster than a train step (docs/BENCHMARKS.md).
"""

from __future__ import annotations

from typing import Any

import grain
import numpy as np

from iga_jax.features import CacheSource, FeatureCache


def to_float32(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """fp16 features and maps -> fp32 (the model computes in fp32); region stays boolean."""
    return {
        "vision": batch["vision"].astype(np.float32),
        "text": batch["text"].astype(np.float32),
        "target": batch["target"].astype(np.float32),
        "region": batch["region"].astype(bool),
    }


def train_dataset(cache: FeatureCache, split: str, batch_size: int, seed: int) -> grain.MapDataset:
    """Shuffled (reshuffled every epoch), repeated forever, batched, converted."""
    source = CacheSource(cache, split)
    if len(source) < batch_size:
        from iga_jax.errors import CacheError

        raise CacheError(f"{cache.root}: split {split!r} has {len(source)} samples, fewer than train.batch_size={batch_size}")
    return (
        grain.MapDataset.source(source)
        .seed(seed)
        .shuffle()
        .repeat(None)
        .batch(batch_size, drop_remainder=True)
        .map(to_float32)
    )


def eval_batches(cache: FeatureCache, split: str, batch_size: int) -> Any:
    """Every sample of `split` once, in cache order, in batches (the last one may be smaller)."""
    source = CacheSource(cache, split)
    return grain.MapDataset.source(source).batch(batch_size, drop_remainder=False).map(to_float32)
