"""data/loader.py: bounded read-ahead (memory flat in the cache size), batched reads equal to per-sample ones."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from iga_jax.cache import FeatureCache
from iga_jax.data import loader


@pytest.fixture
def counted(monkeypatch, tiny_cache):
    """The tiny cache, with every sample the loader reads counted (reads happen on grain's threads)."""
    cache = FeatureCache(tiny_cache)
    reads = [0]
    lock = threading.Lock()
    take = FeatureCache.take

    def counting(self, indices):
        with lock:
            reads[0] += len(indices)
        return take(self, indices)

    monkeypatch.setattr(FeatureCache, "take", counting)
    return cache, reads


def _settle(reads, wait=1.0):
    """Give background readers time to run ahead, as they would during a train step."""
    before = -1
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline and reads[0] != before:
        before = reads[0]
        time.sleep(0.2)
    return reads[0]


def test_training_reads_ahead_a_few_batches_only(counted):
    # grain's default (16 threads, 500 elements) read 500 batches ahead: 9.9 GB RSS on the demo-size cache.
    cache, reads = counted
    bs = 8
    it = iter(loader.train_dataset(cache, "train", bs, seed=0))
    for _ in range(3):
        next(it)
    ahead = loader.PREFETCH + loader.THREADS
    assert _settle(reads) <= (3 + ahead) * bs, (reads[0], ahead)


def test_evaluation_does_not_read_the_split_whole(counted):
    cache, reads = counted
    n = len(cache.indices("val"))
    it = iter(loader.eval_batches(cache, "val", 4))
    next(it)
    assert n > (2 + loader.PREFETCH + loader.THREADS) * 4  # the split is larger than the bound checked
    assert _settle(reads) <= (1 + loader.PREFETCH + loader.THREADS) * 4


def test_batches_equal_per_sample_reads_in_order_and_resume(tiny_cache):
    cache = FeatureCache(tiny_cache)
    src = loader.CacheSource(cache, "train")
    ds = loader.train_dataset(cache, "train", 8, seed=3)
    it = iter(ds)
    first = [next(it) for _ in range(3)]
    state = it.get_state()
    fourth = next(it)
    again = iter(ds)
    again.set_state(state)
    resumed = next(again)
    for k in ("vision", "text", "target", "region"):
        np.testing.assert_array_equal(resumed[k], fourth[k], err_msg=k)
    # Batch contents are the shuffled samples, read one by one through the cache's index.
    import grain

    order = grain.MapDataset.range(len(src)).seed(3).shuffle()
    for b, batch in enumerate(first):
        for j in range(8):
            s = src[order[b * 8 + j]]
            np.testing.assert_array_equal(batch["vision"][j], s["vision"].astype(np.float32))
            np.testing.assert_array_equal(batch["target"][j], s["target"].astype(np.float32))
            np.testing.assert_array_equal(batch["text"][j], s["text"])
    ev = list(loader.eval_batches(cache, "val", 5))
    val = cache.indices("val")
    assert sum(len(b["vision"]) for b in ev) == len(val)
    np.testing.assert_array_equal(ev[-1]["vision"][-1], cache[val[-1]]["vision"].astype(np.float32))
