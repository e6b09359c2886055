"""Cache bytes and loader speed of one feature cache, for format v1 (features per task) against v2 (per image).

    .venv/bin/python benchmarks/cache_v2.py --cache CACHE_V2                       # this tree's code
    .venv/bin/python benchmarks/cache_v2.py --cache CACHE_V1 --root OLD_CHECKOUT    # a v1 checkout's code

Run it on a v1 cache with the code of a v1 checkout (`git worktree add --detach OLD <v1 commit>`),
then on the same cache migrated (`iga cache migrate CACHE_V1 --out CACHE_V2`) with this tree's code.
Reports the cache's bytes (every file its manifest lists), samples and feature rows, and the
train loader's samples/s (data/loader.py `train_dataset`: shuffled global batches, fp16 -> fp32),
median of `--reps` passes of `--batches` batches after one warm-up pass (the page cache is warm:
the cache fits in memory, as it does during training), and this process's peak RSS. One JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

from _timing import load_average, machine  # this script's folder is on sys.path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", required=True, help="feature cache directory (v1 or v2, matching --root's code)")
    p.add_argument("--root", default=str(Path(__file__).resolve().parents[1]),
                   help="repository whose iga_jax/ and data/ to import (default: this script's)")
    p.add_argument("--batch", type=int, default=16, help="samples per batch (config demo's train.batch_size)")
    p.add_argument("--batches", type=int, default=40, help="batches per timed pass")
    p.add_argument("--reps", type=int, default=5, help="timed passes; the median is reported")
    a = p.parse_args()
    sys.path.insert(0, a.root)
    try:
        from iga_jax.cache import FeatureCache
    except ImportError:  # a v1 checkout
        from iga_jax.features import FeatureCache
    from iga_jax.data.loader import train_dataset

    cache = FeatureCache(a.cache)
    info = cache.info()
    it = iter(train_dataset(cache, "train", a.batch, 0))
    for _ in range(a.batches):  # warm-up: page cache, threads
        next(it)
    rates = []
    for _ in range(a.reps):
        t = time.perf_counter()
        for _ in range(a.batches):
            next(it)
        rates.append(a.batches * a.batch / (time.perf_counter() - t))
    print(json.dumps({
        "cache": str(Path(a.cache).resolve()), "code": a.root, "format": info["format"],
        "samples": info["samples"], "feature_rows": info.get("images", info["samples"]),
        "bytes": info["bytes"], "mb": round(info["bytes"] / 1e6, 1),
        "loader_samples_per_s": round(statistics.median(rates), 1), "loader_rates": [round(r, 1) for r in rates],
        "batch": a.batch, "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3, 1),
        "loadavg": load_average(), "machine": machine(),
    }))


if __name__ == "__main__":
    main()
