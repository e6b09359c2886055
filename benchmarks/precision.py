"""bf16 / fp16 on the feature path: train-step speed, and what the reduced precision costs in accuracy.

    .venv/bin/python benchmarks/precision.py                      # b32 batch 8 speed + tiny accuracy
    .venv/bin/python benchmarks/precision.py --speed-configs b32 b16 --rounds 3
    .venv/bin/python benchmarks/precision.py --cache demo_out/cache_aug   # + round-trip error of real cached features

Two questions, answered in one run:
  1. Speed. The JAX train step with `model.dtype=float32` against `model.dtype=bfloat16` (bf16
     convs and dense layers, float32 params, float32 logits and loss), interleaved A B A B ... so
     that load on this shared machine hits both alike; the median over rounds is reported.
  2. Accuracy. The tiny config trained on the synthetic cache with each compute dtype (same seed,
     same batches), then validated (top-1 hit, KLD, SIM, NSS). And for a *storage* path, the
     float32-trained model validated on vision features rounded to float16 and to bfloat16 (what a
     half-size cache would feed it): the change in the metrics and the largest logit change.
     With --cache, the relative round-trip error of real cached features is printed as well.
Prints markdown tables for docs/BENCHMARKS.md and, with --json, the raw numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import ml_dtypes  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.train_throughput import bench  # noqa: E402
from iga_jax import config as config_lib  # noqa: E402
from iga_jax import metrics  # noqa: E402

DTYPES = ("float32", "bfloat16")


def speed(config: str, batch: int, rounds: int, steps: int) -> dict[str, dict]:
    """Median samples/s per compute dtype, the dtypes interleaved round by round."""
    runs: dict[str, list[dict]] = {d: [] for d in DTYPES}
    for _ in range(rounds):
        for d in DTYPES:
            cfg = config_lib.get_config(config, [f"model.dtype={d}"])
            runs[d].append(bench(cfg, batch, steps, warmup=1))
    out = {}
    for d, rs in runs.items():
        out[d] = {
            "samples_per_s": statistics.median(r["samples_per_s"] for r in rs),
            "runs": [round(r["samples_per_s"], 2) for r in rs],
            "compile_s": statistics.median(r["compile_s"] for r in rs),
        }
    return out


def _val_metrics(model, cache, batch: int, vision_dtype=None) -> tuple[dict, np.ndarray]:
    """Metrics on the val split, optionally with vision features rounded through `vision_dtype`."""
    from iga_jax.data.loader import eval_batches
    from iga_jax.train.evaluate import _forward

    logits, targets, regions = [], [], []
    for b in eval_batches(cache, "val", batch):
        v = b["vision"]
        if vision_dtype is not None:
            v = v.astype(vision_dtype).astype(np.float32)
        logits.append(np.asarray(_forward(model, v, b["text"])))
        targets.append(b["target"])
        regions.append(b["region"])
    lg = np.concatenate(logits)
    image_ids = cache.meta("image_id")[cache.indices("val")]
    return metrics.summarize(metrics.softmax_map(lg), np.concatenate(targets), np.concatenate(regions), image_ids), lg


def accuracy(steps: int) -> dict[str, dict]:
    from iga_jax.cache import FeatureCache
    from iga_jax.data.synth_cache import build_synthetic_cache
    from iga_jax.train.evaluate import load_run
    from iga_jax.train.trainer import train

    keep = ("top1_hit", "kld", "sim", "nss", "instruction_sensitivity")
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = config_lib.get_config("tiny", ["train.progress=false", f"train.steps={steps}"])
        cache_dir = build_synthetic_cache(base, os.path.join(tmp, "cache"))
        cache = FeatureCache(cache_dir)
        for d in DTYPES:
            cfg = config_lib.apply_overrides(base, [f"model.dtype={d}"])
            train(cfg, os.path.join(tmp, d), cache_dir)
            # Validate every trained model in float32 compute too: export ships float32.
            _, model, _ = load_run(os.path.join(tmp, d), compute_dtype="float32")
            m, _ = _val_metrics(model, cache, 64)
            out[f"train {d}, eval float32"] = {k: m[k] for k in keep}
        _, model, _ = load_run(os.path.join(tmp, "float32"))
        ref, ref_logits = _val_metrics(model, cache, 64)
        for name, dt in (("float16", np.float16), ("bfloat16", ml_dtypes.bfloat16)):
            m, lg = _val_metrics(model, cache, 64, vision_dtype=dt)
            out[f"train float32, features stored {name}"] = {
                **{k: m[k] for k in keep},
                "max_abs_logit_change": float(np.abs(lg - ref_logits).max()),
                "logit_scale": float(np.abs(ref_logits).max()),
            }
    return out


def roundtrip(cache_dir: str, n: int = 64) -> dict[str, float]:
    from iga_jax.cache import FeatureCache

    cache = FeatureCache(cache_dir)
    v = np.stack([cache[i]["vision"] for i in range(min(n, len(cache)))]).astype(np.float32)
    out = {"absmax": float(np.abs(v).max())}
    for name, dt in (("float16", np.float16), ("bfloat16", ml_dtypes.bfloat16)):
        err = np.abs(v.astype(dt).astype(np.float32) - v)
        out[f"{name}_rel_rms"] = float(np.sqrt((err**2).mean() / (v**2).mean()))
        out[f"{name}_overflow"] = int(np.isinf(v.astype(dt).astype(np.float32)).sum())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speed-configs", nargs="*", default=["b32"], help="registry configs whose train step is timed per dtype")
    ap.add_argument("--batch", type=int, default=8, help="batch size of the timed train step")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved float32/bfloat16 rounds (median reported)")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per round (median inside a round)")
    ap.add_argument("--train-steps", type=int, default=300, help="training steps of the tiny accuracy runs")
    ap.add_argument("--cache", default=None, help="a real feature cache: also print the fp16/bf16 round-trip error of its features")
    ap.add_argument("--json", action="store_true", help="also print the raw numbers as JSON")
    args = ap.parse_args()

    print(f"load average before: {os.getloadavg()[0]:.1f}", flush=True)
    results: dict = {"speed": {}, "accuracy": accuracy(args.train_steps)}
    for c in args.speed_configs:
        results["speed"][c] = speed(c, args.batch, args.rounds, args.steps)
    if args.cache:
        results["roundtrip"] = roundtrip(args.cache)
    print(f"load average after: {os.getloadavg()[0]:.1f}")

    print("\n| config | batch | compute dtype | samples/s (median) | rounds | compile (s) | vs float32 |")
    print("|---|---|---|---|---|---|---|")
    for c, per in results["speed"].items():
        f32 = per["float32"]["samples_per_s"]
        for d, r in per.items():
            print(f"| {c} | {args.batch} | {d} | {r['samples_per_s']:.2f} | {r['runs']} | {r['compile_s']:.2f} | {r['samples_per_s'] / f32:.2f}x |")
    print(f"\n| tiny, {args.train_steps} steps, val split | top-1 | KLD | SIM | NSS | sensitivity | max logit change |")
    print("|---|---|---|---|---|---|---|")
    for name, m in results["accuracy"].items():
        ch = f"{m['max_abs_logit_change']:.2e} (of {m['logit_scale']:.1f})" if "max_abs_logit_change" in m else "–"
        print(f"| {name} | {m['top1_hit']:.3f} | {m['kld']:.3f} | {m['sim']:.3f} | {m['nss']:.2f} | {m['instruction_sensitivity']:.3f} | {ch} |")
    if "roundtrip" in results:
        print(f"\nreal features ({args.cache}): {json.dumps(results['roundtrip'])}")
    if args.json:
        print(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
