"""Train-step throughput of the IGANet decoder on this CPU, JAX against PyTorch, interleaved.

    .venv/bin/python benchmarks/train_throughput.py                       # b32 and b16 at batch 8 and 32, 3 reps
    .venv/bin/python benchmarks/train_throughput.py --configs b32 --batches 8 --reps 5 --steps 4 \
        --variants model.conv_impl=patches --torch both

Everything is built and compiled first: for each (config, batch) row the shipped JAX train step
(plus one JAX step per --variants override), the PyTorch twin (benchmarks/torch_reference.py)
eager and under torch.compile. Then come `--reps` repetitions; each measures the matmul peak
(f32 `jnp.dot`, 2048^3 and 4096^3, best) and then, row after row, times every implementation
back to back (`--warmup` untimed steps, then `--steps` timed ones, median). So the two
frameworks of a row are always timed within seconds of each other, and a change in the machine's
state between repetitions shows as spread across repetitions rather than as a ratio.

Reported per row and implementation: compile time (first call), step time per repetition and its
median, samples/s, JAX/this per repetition and its median (> 1: the shipped JAX step is faster),
each JAX row against torch eager and torch.compile (median of the per-repetition ratios), the
step's FLOPs (XLA's cost analysis; the torch rows count the `repeat` formulation the twin
computes), GFLOP/s and % of that repetition's matmul peak (median), and memory: the whole
process's peak RSS while that implementation stepped (VmHWM, reset before each block), how far
its setup (model, optimiser, compile, first steps) raised the peak above the RSS before it
("setup +", what the row allocated), and how far its timed steps went above the RSS before them. Prints markdown tables; --json adds the raw numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # this checkout's iga_jax, not an installed one
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))  # torch_reference lives beside this script

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from iga_jax import config as config_lib  # noqa: E402  (sets the XLA defaults before jax initialises)
from iga_jax.train import parallel  # noqa: E402
from iga_jax.train.trainer import make_optimizer, train_step  # noqa: E402


def matmul_peak_gflops(sizes=(2048, 4096), reps: int = 5) -> float:
    """Best f32 matmul GFLOP/s over a few sizes: the practical compute peak of this machine."""
    best = 0.0
    f = jax.jit(jnp.dot)
    for n in sizes:
        a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
        b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
        f(a, b).block_until_ready()
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            f(a, b).block_until_ready()
            times.append(time.perf_counter() - t)
        best = max(best, 2 * n**3 / statistics.median(times) / 1e9)
    return best


def _status_kb(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return float(line.split()[1])
    return float("nan")


def reset_peak_rss() -> bool:
    """Reset this process's VmHWM to its current RSS (Linux clear_refs 5); False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def inputs(m: config_lib.ModelConfig, batch: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "vision": rng.normal(size=(batch, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32),
        "text": rng.normal(size=(batch, m.text_dim)).astype(np.float32),
        "target": rng.random((batch, m.map_hw, m.map_hw)).astype(np.float32),
    }


def step_flops(cfg: config_lib.Config, data: dict[str, np.ndarray]) -> float:
    """XLA's FLOP count of cfg's train step. Counted on its lax twin: XLA's cost analysis does not see
    into custom calls (conv_impl onednn's convolutions), and conv_impl never changes the function."""
    cfg = config_lib.apply_overrides(cfg, ["model.conv_impl=lax"])
    model = cfg.model.create(0)
    optimizer = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
    return float(train_step.lower(model, optimizer, data).compile().cost_analysis().get("flops", float("nan")))


def setup_jax(cfg: config_lib.Config, batch: int, warmup: int) -> dict:
    """The shipped train step (train/trainer.py), compiled and warmed up; data parallel over every device."""
    model = cfg.model.create(0)
    optimizer = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
    mesh = parallel.make_mesh()
    parallel.replicate(model, mesh)
    parallel.replicate(optimizer, mesh)
    data = parallel.shard_batch(inputs(cfg.model, batch), mesh)
    t = time.perf_counter()
    compiled = train_step.lower(model, optimizer, data).compile()
    compile_s = time.perf_counter() - t
    flops = float(compiled.cost_analysis().get("flops", float("nan")))
    if model.conv_impl == "onednn":  # custom calls, which XLA cannot count
        flops = step_flops(cfg, inputs(cfg.model, batch))

    def step() -> float:
        return float(train_step(model, optimizer, data)[0])  # the trainer syncs on the loss every step too

    for _ in range(warmup):
        step()
    return {"step": step, "compile_s": compile_s, "step_gflop": flops / 1e9}


def setup_torch(cfg: config_lib.Config, batch: int, compiled: bool, warmup: int, repeat_flops: float) -> dict:
    """The same decoder, loss and AdamW step in PyTorch (eager or torch.compile), same threads."""
    import torch
    import torch_reference as tr

    m = cfg.model
    net = tr.from_jax(m, m.create(0))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    d = {k: torch.from_numpy(v) for k, v in inputs(m, batch).items()}

    def step() -> float:
        opt.zero_grad(set_to_none=True)
        loss = tr.cross_entropy(net(d["vision"], d["text"]), d["target"])
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.train.grad_clip)
        opt.step()
        return float(loss)

    # dynamic=False: with automatic dynamic shapes inductor 2.13 crashed on the second batch size.
    # Every row keeps its own compiled graph (dynamo guards on the closure's tensors), so no reset.
    fn = torch.compile(step, dynamic=False) if compiled else step
    t0 = time.perf_counter()
    fn()  # the first call compiles (torch.compile) or warms up (eager)
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        fn()
    # The twin materialises the upsampled input like upsample_impl=repeat: count that step's FLOPs.
    return {"step": fn, "compile_s": compile_s, "step_gflop": repeat_flops / 1e9}


def measured_setup(fn, *args) -> dict:
    """fn(*args), with how far the process's peak RSS rose above its RSS before (MB): what the row allocated."""
    reset = reset_peak_rss()
    rss0 = _status_kb("VmRSS")
    out = fn(*args)
    out["setup_rss_mb"] = (_status_kb("VmHWM") - rss0) / 1024 if reset else float("nan")
    return out


def time_steps(step, warmup: int, steps: int) -> tuple[float, float, float]:
    """(median step seconds, peak RSS MB while stepping, MB above the RSS before)."""
    reset = reset_peak_rss()
    rss0 = _status_kb("VmRSS")
    for _ in range(warmup):
        step()
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    hwm = _status_kb("VmHWM") if reset else float("nan")
    return statistics.median(times), hwm / 1024, (hwm - rss0) / 1024


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["b32", "b16"], help="registry configs to time (default: b32 b16)")
    p.add_argument("--batches", nargs="+", type=int, default=[8, 32], help="batch sizes to time (default: 8 32)")
    p.add_argument("--reps", type=int, default=3, help="interleaved repetitions (default 3; the medians are reported)")
    p.add_argument("--steps", type=int, default=4, help="timed steps per implementation and repetition; their median is that repetition's")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps before each timed block (after 2 at setup)")
    p.add_argument("--json", action="store_true", help="also print the raw results as JSON")
    p.add_argument("--variants", nargs="*", default=[], metavar="OVERRIDES",
                   help="extra JAX rows, each a '+'-joined list of config overrides, e.g. model.conv_impl=patches")
    p.add_argument("--torch", choices=["none", "eager", "both"], default="both",
                   help="also time the PyTorch twin (benchmarks/torch_reference.py): eager, and torch.compile with 'both'")
    p.add_argument("--torch-threads", type=int, default=os.cpu_count() or 1, help="torch.set_num_threads (default: all CPUs, as XLA uses)")
    p.add_argument("--torch-denormals", choices=["flush", "keep"], default="flush",
                   help="torch.set_flush_denormal: XLA:CPU flushes denormals to zero, so the fair twin does too (default flush)")
    p.add_argument("--cpu-devices", type=int, default=1, help="split the CPU into N JAX devices; the JAX step is then data parallel")
    args = p.parse_args()
    if args.reps < 1 or args.steps < 1 or args.cpu_devices < 1:
        p.error("--reps, --steps and --cpu-devices must be >= 1")
    if args.cpu_devices > 1:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)  # before the first computation starts the client

    if args.torch != "none":
        import torch

        torch.set_num_threads(args.torch_threads)
        torch.set_flush_denormal(args.torch_denormals == "flush")

    # Build and compile everything first; the repetitions then only run steps.
    impls = []  # (config, batch, impl name, setup dict)
    for c in args.configs:
        for b in args.batches:
            cfg = config_lib.get_config(c)
            data = inputs(cfg.model, b)
            impls.append((c, b, "jax", measured_setup(setup_jax, cfg, b, 2)))
            for v in args.variants:
                impls.append((c, b, f"jax {v}", measured_setup(setup_jax, config_lib.apply_overrides(cfg, v.split("+")), b, 2)))
            if args.torch != "none":
                repeat = step_flops(config_lib.apply_overrides(cfg, ["model.upsample_impl=repeat"]), data)
                impls.append((c, b, "torch eager", measured_setup(setup_torch, cfg, b, False, 2, repeat)))
            if args.torch == "both":
                try:
                    impls.append((c, b, "torch.compile", measured_setup(setup_torch, cfg, b, True, 2, repeat)))
                except Exception as e:  # noqa: BLE001 - report a compiler failure, keep the other rows
                    print(f"torch.compile failed for {c} batch {b}: {type(e).__name__}: {str(e).splitlines()[0]}", file=sys.stderr)

    peaks, res = [], {(c, b, n): {"step_s": [], "rss_mb": [], "rss_above_mb": []} for c, b, n, _ in impls}
    for rep in range(args.reps):
        peaks.append(matmul_peak_gflops())
        for c, b, n, s in impls:
            step_s, rss, above = time_steps(s["step"], args.warmup, args.steps)
            r = res[(c, b, n)]
            r["step_s"].append(step_s)
            r["rss_mb"].append(rss)
            r["rss_above_mb"].append(above)
        print(f"repetition {rep + 1}/{args.reps} done, load {open('/proc/loadavg').read().split()[0]}", file=sys.stderr)

    rows = []
    for c, b, n, s in impls:
        r = res[(c, b, n)]
        jax_s = res[(c, b, "jax")]["step_s"]
        gflops = [s["step_gflop"] / t for t in r["step_s"]]
        row = {"config": c, "batch": b, "impl": n, "compile_s": s["compile_s"], "step_gflop": s["step_gflop"],
               "step_s_reps": r["step_s"], "step_s": statistics.median(r["step_s"]),
               "samples_per_s": b / statistics.median(r["step_s"]),
               "jax_over_this_reps": [t / j for j, t in zip(jax_s, r["step_s"], strict=True)],
               "gflops_per_s": statistics.median(gflops),
               "pct_of_peak": statistics.median(100 * g / pk for g, pk in zip(gflops, peaks, strict=True)),
               "peak_rss_mb": max(r["rss_mb"]), "rss_above_mb": max(r["rss_above_mb"]), "setup_rss_mb": s["setup_rss_mb"]}
        row["jax_over_this"] = statistics.median(row["jax_over_this_reps"])
        if n.startswith("jax"):
            for other in ("torch eager", "torch.compile"):
                if (c, b, other) in res:
                    row[f"vs {other}"] = statistics.median(
                        t / j for j, t in zip(r["step_s"], res[(c, b, other)]["step_s"], strict=True))
        rows.append(row)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {jax.device_count()} JAX device(s), "
          f"jax {jax.__version__}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, torch denormals {args.torch_denormals}, "
          f"{args.reps} interleaved reps x {args.steps} steps; matmul peak per rep (GFLOP/s, f32): "
          + ", ".join(f"{pk:.0f}" for pk in peaks))
    print("| config | batch | impl | compile (s) | step (s) per rep | step (s, median) | samples/s | JAX/this per rep | JAX/this (median) "
          "| vs torch eager | vs torch.compile | GFLOP/step | GFLOP/s | % of matmul peak | peak RSS (MB) | setup + (MB) | steps + (MB) |")
    print("|" + "---|" * 17)
    for r in rows:
        vs = [f"{r[k]:.2f}x" if k in r else "" for k in ("vs torch eager", "vs torch.compile")]
        print(f"| {r['config']} | {r['batch']} | {r['impl']} | {r['compile_s']:.2f} | {', '.join(f'{t:.3f}' for t in r['step_s_reps'])} "
              f"| {r['step_s']:.3f} | {r['samples_per_s']:.2f} | {', '.join(f'{x:.2f}' for x in r['jax_over_this_reps'])} "
              f"| {r['jax_over_this']:.2f}x | {vs[0]} | {vs[1]} | {r['step_gflop']:.1f} | {r['gflops_per_s']:.0f} | {r['pct_of_peak']:.0f}% "
              f"| {r['peak_rss_mb']:.0f} | {r['setup_rss_mb']:.0f} | {r['rss_above_mb']:.0f} |")
    if args.json:
        print(json.dumps({"peak_gflops": peaks, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
