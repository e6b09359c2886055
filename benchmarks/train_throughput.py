"""Train-step throughput of the IGANet decoder on this CPU, against the measured matmul peak.

    .venv/bin/python benchmarks/train_throughput.py                       # b32 at batch 8 and 32
    .venv/bin/python benchmarks/train_throughput.py --configs b32 b16 --batches 8 32 --steps 10

For each (config, batch) it reports, in one run and side by side:
  - compile time of the jitted train step (separately from the step time),
  - median step time and train samples/s,
  - the step's FLOPs from XLA's cost analysis and the achieved GFLOP/s,
  - that against the matmul peak measured in the same process (f32, 2048^3 and 4096^3, best),
  - peak RSS of the process,
  - the same step in the PyTorch twin (benchmarks/torch_reference.py), eager and torch.compile,
    with its samples/s and the JAX/torch ratio ("vs JAX" > 1 means JAX is faster).
Prints a markdown table (paste into docs/BENCHMARKS.md) and, with --json, the raw numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from iga_jax.train.trainer import make_optimizer, train_step

from iga_jax import config as config_lib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # torch_reference lives beside this script


def matmul_peak_gflops(sizes=(2048, 4096), reps: int = 5) -> float:
    """Best f32 matmul GFLOP/s over a few sizes: the practical compute peak of this machine."""
    best = 0.0
    for n in sizes:
        a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
        b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
        f = jax.jit(jnp.dot)
        f(a, b).block_until_ready()
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            f(a, b).block_until_ready()
            times.append(time.perf_counter() - t)
        best = max(best, 2 * n**3 / statistics.median(times) / 1e9)
    return best


def bench(cfg: config_lib.Config, batch: int, steps: int, warmup: int = 2) -> dict:
    m = cfg.model
    model = m.create(0)
    tx, _ = make_optimizer(cfg.train)
    optimizer = nnx.Optimizer(model, tx, wrt=nnx.Param)
    rng = np.random.default_rng(0)
    data = {
        "vision": rng.normal(size=(batch, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32),
        "text": rng.normal(size=(batch, m.text_dim)).astype(np.float32),
        "target": rng.random((batch, m.map_hw, m.map_hw)).astype(np.float32),
    }
    t = time.perf_counter()
    compiled = train_step.lower(model, optimizer, data).compile()
    compile_s = time.perf_counter() - t
    flops = float(compiled.cost_analysis().get("flops", float("nan")))
    for _ in range(warmup):
        float(train_step(model, optimizer, data)[0])
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        loss = float(train_step(model, optimizer, data)[0])  # same sync as the trainer
        times.append(time.perf_counter() - t)
    step_s = statistics.median(times)
    return {
        "loss": loss,  # after warmup + steps updates: flags that change the numbers show here
        "config": cfg.name,
        "batch": batch,
        "compile_s": compile_s,
        "step_s": step_s,
        "samples_per_s": batch / step_s,
        "step_gflop": flops / 1e9,
        "gflops_per_s": flops / step_s / 1e9,
    }


def bench_torch(cfg: config_lib.Config, batch: int, steps: int, compiled: bool, warmup: int = 2) -> dict:
    """The same decoder, loss and AdamW step in PyTorch (eager or torch.compile), same threads."""
    import torch
    import torch_reference as tr

    torch.set_num_threads(os.cpu_count() or 1)
    m = cfg.model
    net = tr.from_jax(m, m.create(0))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    rng = np.random.default_rng(0)
    v = torch.from_numpy(rng.normal(size=(batch, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32))
    t = torch.from_numpy(rng.normal(size=(batch, m.text_dim)).astype(np.float32))
    y = torch.from_numpy(rng.random((batch, m.map_hw, m.map_hw)).astype(np.float32))

    def step():
        opt.zero_grad(set_to_none=True)
        loss = tr.cross_entropy(net(v, t), y)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.train.grad_clip)
        opt.step()
        return float(loss)

    if compiled:
        torch._dynamo.reset()  # a fresh graph per (config, batch): no dynamic-shape recompiles
    # dynamic=False: with automatic dynamic shapes inductor 2.13 crashed on the second batch size.
    fn = torch.compile(step, dynamic=False) if compiled else step
    t0 = time.perf_counter()
    fn()  # the first call compiles (torch.compile) or warms up (eager)
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    step_s = statistics.median(times)
    # The twin materialises the upsampled input like upsample_impl=repeat: count that step's FLOPs.
    ref = config_lib.apply_overrides(cfg, ["model.upsample_impl=repeat"])
    jm = ref.model.create(0)
    jopt = nnx.Optimizer(jm, make_optimizer(ref.train)[0], wrt=nnx.Param)
    data = {"vision": v.numpy(), "text": t.numpy(), "target": y.numpy()}
    flops = float(train_step.lower(jm, jopt, data).compile().cost_analysis().get("flops", float("nan")))
    return {"config": cfg.name, "batch": batch, "impl": "torch.compile" if compiled else "torch eager",
            "compile_s": compile_s, "step_s": step_s, "samples_per_s": batch / step_s, "step_gflop": flops / 1e9}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["b32"], help="registry configs to time")
    p.add_argument("--batches", nargs="+", type=int, default=[8, 32], help="batch sizes to time")
    p.add_argument("--steps", type=int, default=8, help="timed steps per (config, batch); the median is reported")
    p.add_argument("--json", action="store_true", help="also print the raw results as JSON")
    p.add_argument("--variants", nargs="*", default=[], metavar="OVERRIDE",
                   help="extra JAX rows with a config override each, e.g. model.upsample_impl=repeat")
    p.add_argument("--torch", choices=["none", "eager", "both"], default="both",
                   help="also time the PyTorch twin (benchmarks/torch_reference.py): eager, and torch.compile with 'both'")
    args = p.parse_args()

    peak = matmul_peak_gflops()
    rows = []
    for c in args.configs:
        for b in args.batches:
            cfg = config_lib.get_config(c)
            rows.append({"impl": "jax", **bench(cfg, b, args.steps)})
            for v in args.variants:
                rows.append({**bench(config_lib.apply_overrides(cfg, [v]), b, args.steps), "impl": f"jax {v}"})
            if args.torch != "none":
                rows.append(bench_torch(cfg, b, args.steps, compiled=False))
            if args.torch == "both":
                try:
                    rows.append(bench_torch(cfg, b, args.steps, compiled=True))
                except Exception as e:  # noqa: BLE001 - report a compiler failure as a row, keep the others
                    print(f"torch.compile failed for {c} batch {b}: {type(e).__name__}: {str(e).splitlines()[0]}", file=sys.stderr)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}, "
          f"matmul peak {peak:.0f} GFLOP/s (f32), peak RSS {rss_mb:.0f} MB, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    print("| config | batch | impl | compile (s) | step (s, median) | samples/s | vs JAX | GFLOP/step | GFLOP/s | % of matmul peak |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    jax_rate = {}
    for r in rows:
        key = (r["config"], r["batch"])
        if r["impl"] == "jax":
            jax_rate[key] = r["samples_per_s"]
            flops = r["step_gflop"]
        # The torch twin computes the same function; GFLOP/s are counted on the JAX step's FLOPs.
        gflops = r.get("step_gflop", flops) / r["step_s"]
        print(f"| {r['config']} | {r['batch']} | {r['impl']} | {r['compile_s']:.2f} | {r['step_s']:.3f} | {r['samples_per_s']:.2f} | "
              f"{jax_rate[key] / r['samples_per_s']:.2f}x | {r.get('step_gflop', flops):.1f} | {gflops:.0f} | {100 * gflops / peak:.0f}% |")
    if args.json:
        print(json.dumps({"peak_gflops": peak, "peak_rss_mb": rss_mb, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
