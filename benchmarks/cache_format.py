"""Feature-cache storage: .npy shards with memmap against ArrayRecord, read the way training reads.

    .venv/bin/python benchmarks/cache_format.py                  # b32 shapes, 512 samples
    .venv/bin/python benchmarks/cache_format.py --config tiny --samples 2048

Both stores hold the same samples (vision fp16 [h,w,Dv], target fp16 [H,W], region uint8,
text index). The timed pass is what the grain train pipeline does: shuffled random access,
one sample at a time, decoded to numpy arrays. Also reports the loader's full pipeline rate
(data/loader.py, fp16 -> fp32 batches) for comparison with the train step.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from iga_jax import config as config_lib


def _write_array_record(path: Path, samples: list[dict]) -> None:
    from array_record.python import array_record_module as ar

    w = ar.ArrayRecordWriter(str(path), "group_size:1")
    for s in samples:
        # Raw bytes with a fixed layout (no pickle): vision | target | region | text index.
        w.write(s["vision"].tobytes() + s["target"].tobytes() + s["region"].tobytes() + np.int32(s["text_index"]).tobytes())
    w.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="b32", help="config whose shapes to use")
    p.add_argument("--samples", type=int, default=512, help="samples in the cache")
    p.add_argument("--reads", type=int, default=400, help="random single-sample reads per repetition")
    p.add_argument("--reps", type=int, default=5, help="repetitions; medians are reported")
    args = p.parse_args()

    from iga_jax.cache import FeatureCache
    from iga_jax.data.loader import train_dataset
    from iga_jax.data.synth_cache import build_synthetic_cache

    cfg = config_lib.get_config(args.config, [f"data.synth_train={args.samples}", "data.synth_val=32"])
    m = cfg.model
    with tempfile.TemporaryDirectory() as tmp:
        root = build_synthetic_cache(cfg, Path(tmp) / "cache")
        cache = FeatureCache(root)
        n = cache.count
        samples = []
        for k, sh in enumerate(cache.manifest["shards"]):
            rows = cache._array(k, "image_row")  # format v2: vision.npy holds one row per image
            for r in range(sh["count"]):
                s = {f: np.asarray(cache._array(k, f)[r]) for f in ("target", "region", "text_index")}
                samples.append({"vision": np.asarray(cache._array(k, "vision")[int(rows[r])]), **s})
        ar_path = Path(tmp) / "cache.array_record"
        _write_array_record(ar_path, samples)

        import grain

        ar_src = grain.sources.ArrayRecordDataSource([str(ar_path)])
        vshape, mshape = (m.feat_hw, m.feat_hw, m.feat_dim), (m.map_hw, m.map_hw)
        nv, nm = int(np.prod(vshape)) * 2, int(np.prod(mshape))

        def read_ar(i):
            b = ar_src[i]
            return (np.frombuffer(b, np.float16, count=nv // 2).reshape(vshape),
                    np.frombuffer(b, np.float16, count=nm, offset=nv).reshape(mshape),
                    np.frombuffer(b, np.uint8, count=nm, offset=nv + 2 * nm).reshape(mshape))

        def read_npy(i):
            s = cache[i]
            return s["vision"], s["target"], s["region"]

        rng = np.random.default_rng(0)
        rates = {"npy+memmap": [], "ArrayRecord": []}
        for _ in range(args.reps):
            idx = rng.integers(0, n, args.reads)
            for name, fn in (("npy+memmap", read_npy), ("ArrayRecord", read_ar)):
                t = time.perf_counter()
                for i in idx:
                    v, tg, rg = fn(int(i))
                    v.sum()  # touch the data, as the batcher does
                rates[name].append(args.reads / (time.perf_counter() - t))

        ds = iter(train_dataset(cache, "train", 8, 0))
        next(ds)
        t = time.perf_counter()
        nb = 50
        for _ in range(nb):
            next(ds)
        loader = nb * 8 / (time.perf_counter() - t)

    bytes_per = (nv + 3 * nm + 4)
    print(f"config {args.config}: {n} samples, {bytes_per / 1e3:.1f} kB of payload per sample")
    print("| store | random single-sample reads/s (median) |")
    print("|---|---|")
    for name, r in rates.items():
        print(f"| {name} | {statistics.median(r):.0f} |")
    print(f"| grain train pipeline (npy, batch 8, fp16->fp32) | {loader:.0f} samples/s |")


if __name__ == "__main__":
    main()
