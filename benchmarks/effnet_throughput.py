"""EfficientNet-Lite0: tower runtimes, `iga cache build` images/s, and warm `iga control` on its bundle.

    python benchmarks/effnet_throughput.py --run RUN [--images 24] [--repeats 3] [--runs 10]

1. The tower at 768 and 384 px, batch 1 and 4, in one process, interleaved so machine noise hits all
   alike: onnxruntime (the cache builder's default runtime), PyTorch channels_last, PyTorch NCHW.
   Median wall seconds per image and this process's CPU seconds per image.
2. build_cache over --images 640x480 PNGs at 768 px with the default runtime (decode, preprocess,
   forward, maps, fp16 shards and hashes): images/s.
3. RUN (a run trained on effnet-lite0 features) exported at 768 and 384 px, then `control` called
   --runs times in one warm process on an RGB-D frame (--frame, e.g. an evaluation scene):
   per-stage medians, and the bundle's files and bytes.
Prints markdown rows (docs/PERFORMANCE.md), with the machine and the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's iga_jax, not an installed one
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _timing import load_line, machine_line  # noqa: E402
from cache_throughput import _dataset  # noqa: E402  (640x480 PNGs + maps + records.jsonl)
from controller_latency import _frame  # noqa: E402  (a 640x480 RGB-D frame and its camera)


def tower_runtimes(repeats: int, threads: int) -> list[str]:
    import torch

    from iga_jax.encoders import effnet

    rows = []
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(4)]
    for size in (768, 384):
        encs = {rt: effnet.load("effnet-lite0", "", spec="effnet-lite0", image_size=size, threads=threads, runtime=rt)
                for rt in effnet.RUNTIMES}
        nchw = effnet.load("effnet-lite0", "", spec="effnet-lite0", image_size=size, threads=threads, runtime="torch-channels_last")
        nchw.module = nchw.module.to(memory_format=torch.contiguous_format)

        def run_nchw(px, enc=nchw):
            with torch.inference_mode():
                return enc.module(torch.from_numpy(px)).numpy()

        fns = {"onnxruntime": encs["onnxruntime"].encode_pixels, "torch channels_last": encs["torch-channels_last"].encode_pixels,
               "torch NCHW": run_nchw}
        px = encs["onnxruntime"].pixels(images)
        for fn in fns.values():
            fn(px[:1])  # warm up
        for batch in (1, 4):
            wall: dict[str, list[float]] = {k: [] for k in fns}
            cpu: dict[str, list[float]] = {k: [] for k in fns}
            for _ in range(repeats):
                for name, fn in fns.items():
                    c0, t0 = time.process_time(), time.perf_counter()
                    fn(px[:batch])
                    wall[name].append((time.perf_counter() - t0) / batch)
                    cpu[name].append((time.process_time() - c0) / batch)
            for name in fns:
                rows.append(f"| {size} | {batch} | {name} | {statistics.median(wall[name]):.3f} | {statistics.median(cpu[name]):.3f} |")
    return rows


def cache_build_rate(n: int, threads: int) -> dict:
    from iga_jax import encoders
    from iga_jax.data.cache_build import build_cache, read_records

    with tempfile.TemporaryDirectory() as tmp:
        data = _dataset(Path(tmp) / "data", n, np.random.default_rng(1))
        vision = encoders.load_vision("effnet-lite0", image_size=768, threads=threads)
        text = encoders.load_text("minilm", threads=threads)
        vision.encode([np.zeros((48, 64, 3), np.uint8)])  # exports/opens the ORT tower outside the timing
        t0 = time.perf_counter()
        build_cache(list(read_records(data)), Path(tmp) / "cache", vision=vision, text=text, map_hw=96, batch=4, progress=False)
        secs = time.perf_counter() - t0
    return {"images": n, "seconds": round(secs, 2), "images_per_s": round(n / secs, 2), "runtime": vision.fingerprint["preprocessing"]["runtime"]}


def controller(run: Path, runs: int, frame_dir: str | None, instruction: str) -> dict:
    import iga_jax.deploy.inputs as inputs
    from iga_jax.deploy.controller import control
    from iga_jax.deploy.runtime import Perception
    from iga_jax.export.bundle import build_bundle

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        frame = _frame(Path(tmp)) if frame_dir is None else {
            "rgb": f"{frame_dir}/rgb.png", "depth": f"{frame_dir}/depth.png", "camera": f"{frame_dir}/cam.json"}
        for size in (768, 384):
            b = Path(tmp) / f"bundle{size}"
            build_bundle(run, b, image_size=size, progress=False)
            files = {p.name: p.stat().st_size for p in b.iterdir()}
            perception = Perception(b)
            rgb = inputs.load_rgb(frame["rgb"])
            cam = inputs.load_camera(frame["camera"])
            depth = inputs.load_depth(frame["depth"], cam.depth_scale)
            stages: dict[str, list[float]] = {}
            for i in range(runs + 1):
                r = control(perception, rgb, instruction, depth=depth, camera=cam)
                if i:
                    for k, v in r["timings_ms"].items():
                        stages.setdefault(k, []).append(v)
            out[size] = {"files": files, "bundle_bytes": sum(files.values()),
                         "warm_ms": {k: round(statistics.median(v), 1) for k, v in stages.items()},
                         "vision_parity": perception.card["vision"]["parity"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="a run trained on effnet-lite0 features (step 3; skipped without it)")
    ap.add_argument("--images", type=int, default=24, help="PNGs for the cache-build rate")
    ap.add_argument("--repeats", type=int, default=3, help="timed repetitions per tower measurement")
    ap.add_argument("--runs", type=int, default=10, help="warm control calls per bundle")
    ap.add_argument("--threads", type=int, default=2, help="torch / onnxruntime intra-op threads")
    ap.add_argument("--frame", default=None, help="a directory with rgb.png, depth.png, cam.json (e.g. `python -m iga_jax.closedloop.frame "
                    "EVAL_SCENE OUT`'s); default: controller_latency.py's synthetic frame")
    ap.add_argument("--instruction", default="pick up the mug by its handle", help="the instruction of the control calls")
    ap.add_argument("--skip", default="", help="comma-separated steps to skip: tower,build,control")
    args = ap.parse_args()
    skip = set(args.skip.split(","))
    print(f"before: {machine_line()}")
    if "tower" not in skip:
        print("| px | batch | runtime | wall s/image | CPU s/image |\n|---|---|---|---|---|")
        print("\n".join(tower_runtimes(args.repeats, args.threads)), flush=True)
        print(load_line())
    if "build" not in skip:
        print("cache build:", json.dumps(cache_build_rate(args.images, args.threads)), flush=True)
        print(load_line())
    if args.run and "control" not in skip:
        print("controller:", json.dumps(controller(Path(args.run), args.runs, args.frame, args.instruction)), flush=True)
    print(f"after: {load_line()}")


if __name__ == "__main__":
    main()
