"""Augmented samples per second for each backend of `iga data augment`, on this machine.

    .venv/bin/python benchmarks/augment_throughput.py [--scenes 8] [--size 320x240] [--workers 2] [--repeats 3]

A source dataset of PyBullet scenes is generated once; then each configuration augments it into
a fresh folder (workers processes; the time includes process start and the backend load, i.e.
what a user waits for) and we count generated samples: (scene, task) pairs of generated scenes,
or paraphrased tasks. Medians over --repeats. The diffusers figure is for a tiny random-weight
Stable Diffusion inpainting pipeline (tests/tiny_diffusers.py), so it measures the plumbing
(loading once, batching, compositing), not a real SD model's cost.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _timing import load_average, machine  # noqa: E402  (this script's folder is on sys.path)

from iga_jax.data.augment import Options, augment  # noqa: E402
from iga_jax.data.dataset import Dataset  # noqa: E402
from iga_jax.data.sim import synth  # noqa: E402


def generated_samples(out: Path) -> int:
    n = 0
    for sc in Dataset(out).scenes():
        src = sc.raw.get("source") or {}
        if src.get("generator") == "iga data augment":
            n += len(sc.tasks)
        else:
            n += sum(1 for t in sc.tasks if (t.raw.get("source") or {}).get("generator") == "iga data augment")
    return n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-diffusers", action="store_true")
    ap.add_argument("--only", default=None, help="run only the configurations whose name contains this")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="iga-augbench-"))
    try:
        src = tmp / "src"
        synth.synthesize(src, scenes=args.scenes, seed=0, workers=args.workers, width=w, height=h, val_frac=0.0, test_frac=0.25)
        configs = {
            "rotate object, opencv fill (K=2)": Options(rotations=2),
            "rotate image, opencv fill (K=2)": Options(rotations=2, rotation_mode="image"),
            "restyle opencv, template prompts (N=2)": Options(restyle=2),
            "paraphrase templates (M=2)": Options(paraphrases=2),
        }
        if not args.no_diffusers:
            from tests.tiny_diffusers import build_tiny_inpaint_pipeline

            pipe = build_tiny_inpaint_pipeline(tmp / "tiny-sd")  # cheap: built even when --only skips it
            configs["restyle diffusers tiny random SD-inpaint, 2 steps (N=2)"] = Options(restyle=2, inpaint=f"diffusers:{pipe}", steps=2, batch=2)
        if args.only:
            configs = {k: v for k, v in configs.items() if args.only in k}
        results = {}
        for name, opts in configs.items():
            rates, secs = [], []
            for r in range(args.repeats):
                out = tmp / f"out-{r}"
                shutil.rmtree(out, ignore_errors=True)
                t0 = time.perf_counter()
                augment(src, out, opts, workers=args.workers)
                dt = time.perf_counter() - t0
                n = generated_samples(out)
                rates.append(n / dt)
                secs.append(dt)
            results[name] = {"samples": n, "median_s": round(statistics.median(secs), 2), "median_samples_per_s": round(statistics.median(rates), 1)}
            print(f"{name:<58} {n:5d} samples  {statistics.median(secs):7.2f} s  {statistics.median(rates):8.1f} samples/s", flush=True)
        print(json.dumps({"scenes": args.scenes, "size": args.size, "workers": args.workers, "repeats": args.repeats, "results": results,
                          "machine": machine(), "load_after": load_average()}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
