"""Feature-cache builder throughput against the bare transformers forward pass; cache size; loader vs train step.

    .venv/bin/python benchmarks/cache_throughput.py [--images 8] [--repeats 3] [--threads 2]

A random-weight OWL-ViT with B/32's vision tower (`owlvit-random:b32`: 12 layers, width 768,
32 px patches) costs exactly what google/owlvit-base-patch32 costs, so it stands in for it.
Per size (768 px -> 24x24, 384 px -> 12x12 through interpolate_pos_encoding), in one process,
batches interleaved so machine noise hits all three alike:
  bare    model.image_embedder on ready pixel values (transformers alone)
  encode  VisionEncoder.encode on uint8 images (numpy preprocessing + the same forward)
  build   build_cache over PNG files on disk (decode, preprocess, forward, maps, fp16, shards, hashes)
Then: bytes per sample of the caches, and grain loader samples/s against the b32 decoder's train-step samples/s
(batch 8, with MiniLM's 384-d text).
Prints one JSON object; medians throughout.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _timing import load_average, machine  # noqa: E402  (this script's folder is on sys.path)


def _dataset(root: Path, n: int, rng: np.random.Generator) -> Path:
    (root / "images").mkdir(parents=True)
    lines = []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"{i}.png"), rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
        amap = np.zeros((480, 640), np.float32)
        amap[200:260, 300:380] = 1
        np.save(root / f"a{i}.npy", amap)
        lines.append(json.dumps({"image": f"images/{i}.png", "instruction": f"pick up object {i % 3}", "affordance": f"a{i}.npy"}))
    (root / "records.jsonl").write_text("\n".join(lines) + "\n")
    return root


def bench_size(size: int, images: list[np.ndarray], data: Path, out: Path, repeats: int, threads: int, batch: int) -> dict:
    import torch

    from iga_jax import encoders
    from iga_jax.data.cache_build import build_cache, read_records

    vision = encoders.load_vision("owlvit-random:b32", image_size=size, threads=threads)
    text = encoders.load_text("minilm", threads=threads)
    batches = [images[i : i + batch] for i in range(0, len(images), batch)]
    pixels = [vision.pixels(b) for b in batches]
    vision.encode_pixels(pixels[0][:1])  # warm up (allocator, oneDNN kernels)
    # Wall time, and this process's CPU time: on a shared machine the second is the steadier
    # measure of how much work each path does (other jobs stretch wall time, not our CPU time).
    wall = {"bare": [], "encode": [], "build": []}
    cpu = {"bare": [], "encode": [], "build": []}

    def timed(key, n, fn):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall[key].append((time.perf_counter() - w) / n)
        cpu[key].append((time.process_time() - c) / n)

    def bare(px):
        with torch.inference_mode():
            vision.model.image_embedder(pixel_values=torch.from_numpy(px), interpolate_pos_encoding=vision.interpolate)

    for r in range(repeats):
        for b, px in zip(batches, pixels, strict=True):
            timed("bare", len(b), lambda px=px: bare(px))
            timed("encode", len(b), lambda b=b: vision.encode(b))
        timed("build", len(images), lambda r=r: build_cache(read_records(data), out / f"{size}-{r}", vision=vision, text=text,
                                                          map_hw=96, batch=batch, progress=False))
    med = {k: statistics.median(v) for k, v in wall.items()}
    cmed = {k: statistics.median(v) for k, v in cpu.items()}
    return {
        "size": size,
        "grid": list(vision.grid),
        "s_per_image": {k: round(v, 4) for k, v in med.items()},
        "images_per_s": {k: round(1 / v, 3) for k, v in med.items()},
        "overhead_vs_bare": {"encode": round(med["encode"] / med["bare"] - 1, 3), "build": round(med["build"] / med["bare"] - 1, 3)},
        "cpu_s_per_image": {k: round(v, 4) for k, v in cmed.items()},
        "cpu_overhead_vs_bare": {"encode": round(cmed["encode"] / cmed["bare"] - 1, 3), "build": round(cmed["build"] / cmed["bare"] - 1, 3)},
        "preprocess_s_per_image": round(statistics.median(_time_preprocess(vision, images)), 4),
    }


def _time_preprocess(vision, images):
    out = []
    for im in images:
        t = time.perf_counter()
        vision.pixels([im])
        out.append(time.perf_counter() - t)
    return out


def bench_loader_vs_train(cache_dir: Path, steps: int = 5) -> dict:
    import jax
    from flax import nnx

    from iga_jax import config
    from iga_jax.cache import FeatureCache
    from iga_jax.data.loader import train_dataset
    from iga_jax.train.trainer import make_optimizer, train_step

    cfg = config.get_config("b32", ["model.text_dim=384"])  # the cache holds MiniLM embeddings
    cache = FeatureCache(cache_dir)
    bs = cfg.train.batch_size
    it = iter(train_dataset(cache, "train", bs, 0))
    next(it)
    t = time.perf_counter()
    n_batches = 40
    for _ in range(n_batches):
        batch = next(it)
    loader_sps = n_batches * bs / (time.perf_counter() - t)

    model = cfg.model.create(0)
    opt = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
    feed = {k: batch[k] for k in ("vision", "text", "target")}
    float(train_step(model, opt, feed)[0])  # compile
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        loss, _ = train_step(model, opt, feed)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - t)
    train_sps = bs / statistics.median(times)
    return {"batch": bs, "loader_samples_per_s": round(loader_sps, 1), "train_samples_per_s": round(train_sps, 2),
            "train_step_s": round(statistics.median(times), 3), "loader_over_train": round(loader_sps / train_sps, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=8, help="images per measurement (multiple of --batch)")
    ap.add_argument("--repeats", type=int, default=3, help="passes over the images per method")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--batch", type=int, default=4, help="images per forward pass")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        os.environ["IGA_HOME"] = str(tmp / "home")
        data = _dataset(tmp / "data", args.images, rng)
        images = [cv2.cvtColor(cv2.imread(str(data / "images" / f"{i}.png")), cv2.COLOR_BGR2RGB) for i in range(args.images)]
        t = time.perf_counter()
        from iga_jax import encoders

        encoders.load_vision("owlvit-random:b32")  # generate + save_pretrained once
        gen_s = time.perf_counter() - t
        results = {"machine": machine(), "load_before": load_average(), "images": args.images, "batch": args.batch,
                   "threads": args.threads, "generate_b32_s": round(gen_s, 1), "sizes": []}
        for size in (768, 384):
            results["sizes"].append(bench_size(size, images, data, tmp / "caches", args.repeats, args.threads, args.batch))
            print(json.dumps(results["sizes"][-1]), file=sys.stderr)
        from iga_jax.cache import FeatureCache

        info = FeatureCache(tmp / "caches" / "768-0").info()
        results["bytes_per_sample_768"] = int(info["bytes_per_sample"])
        results["bytes_per_sample_384"] = int(FeatureCache(tmp / "caches" / "384-0").info()["bytes_per_sample"])
        results["loader_vs_train_b32"] = bench_loader_vs_train(tmp / "caches" / "768-0")
        results["load_after"] = load_average()
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
