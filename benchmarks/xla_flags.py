"""XLA:CPU flags against the b32 train step, one fresh process per flag set.

    .venv/bin/python benchmarks/xla_flags.py [--config b32] [--batch 8] [--steps 4]
    .venv/bin/python benchmarks/xla_flags.py --only ynn_conv ynn_all --rounds 2   # a subset, repeated

XLA reads XLA_FLAGS once, when jaxlib initialises, so each flag set runs
benchmarks/train_throughput.py (JAX only, `--torch none`) in its own subprocess with XLA_FLAGS
set in its environment. The baseline (no XLA_FLAGS) runs first, after each round of flag rows
(`--rounds`) and so also last: the spread between the baseline rows is the noise of this shared
machine, and a flag is a win only beyond it.
Before timing, the flags are checked against the installed jaxlib (`XLA_FLAGS=--help` lists
every flag it knows; an unknown flag aborts the process), and unknown ones are reported and
skipped. Per row: compile time, median step time, samples/s, the ratio to the mean of the
baseline rows, the in-process matmul peak (the flags also change what `jnp.dot` runs on), the
loss after the timed steps (fast-math flags may change numbers), and the load average.
`--grad-check` instead compares the loss and every parameter gradient of one batch, under no flags
and under each flag set, with the same computed in float64.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "train_throughput.py"

from _timing import load_average, machine_line  # noqa: E402  (this script's folder is on sys.path)

# name -> XLA_FLAGS value ("" = none). Defaults of jaxlib 0.10.2 are in the comments
# (from XLA_FLAGS=--help); xla_cpu_use_thunk_runtime and
# xla_cpu_enable_concurrency_optimized_scheduler are listed there as deprecated no-ops and are
# not timed; --xla_force_host_platform_device_count splits devices, it is no speed flag.
CANDIDATES: dict[str, str] = {
    "baseline": "",
    "no_xnnpack": "--xla_cpu_use_xnnpack=false",  # default true
    "onednn": "--xla_cpu_use_onednn=true",  # default false: oneDNN thunks for matmul/conv fusions
    "onednn_fusion_dot": "--xla_cpu_experimental_onednn_fusion_type=dot,eltwise",
    "xnn_graph_greedy": "--xla_cpu_experimental_xnn_graph_fusion_mode=XNN_GRAPH_FUSION_MODE_GREEDY",
    # YNNPACK library fusions (LibraryFusionType in the jaxlib: dot, eltwise, reduce,
    # individual_dot, individual_convolution); the default list is empty.
    "ynn_fusion_dot": "--xla_cpu_experimental_ynn_fusion_type=dot",
    "ynn_conv": "--xla_cpu_experimental_ynn_fusion_type=individual_convolution",
    "ynn_dot_conv": "--xla_cpu_experimental_ynn_fusion_type=dot,individual_convolution",
    "ynn_all": "--xla_cpu_experimental_ynn_fusion_type=dot,eltwise,reduce,individual_convolution",
    "single_thread_eigen": "--xla_cpu_multi_thread_eigen=false",  # default true
    "fast_math": ("--xla_cpu_enable_fast_math=true --xla_cpu_fast_math_honor_nans=false "
                  "--xla_cpu_fast_math_honor_infs=false --xla_cpu_fast_math_honor_division=false "
                  "--xla_cpu_fast_math_honor_functions=false"),
    "vector_width_512": "--xla_cpu_prefer_vector_width=512",  # default 256
    "max_isa_avx2": "--xla_cpu_max_isa=AVX2",  # default: the host's (AVX-512 / AMX here)
    "opt_fast_runtime": "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_RUNTIME",
    "sched_concurrency": "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED",
    "codegen_split_1": "--xla_cpu_parallel_codegen_split_count=1",  # default 32 (compile time only)
}


def known_flags(env: dict[str, str]) -> set[str]:
    """Every flag name the installed jaxlib accepts: XLA prints them for --help (then aborts)."""
    code = "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
    r = subprocess.run([sys.executable, "-c", code], env={**env, "XLA_FLAGS": "--help"},
                       capture_output=True, text=True, timeout=300)
    return set(re.findall(r"--(xla_[a-z0-9_]+)=", r.stdout + r.stderr))


def run_row(name: str, flags: str, args, env: dict[str, str]) -> dict:
    row_env = dict(env)
    if flags:
        row_env["XLA_FLAGS"] = flags
    cmd = [sys.executable, str(SCRIPT), "--configs", args.config, "--batches", str(args.batch), "--steps", str(args.steps),
           "--torch", "none", "--json"]
    load0 = (load_average() or [float('nan')])[0]
    t = time.perf_counter()
    r = subprocess.run(cmd, env=row_env, capture_output=True, text=True, cwd=ROOT, timeout=args.timeout)
    wall = time.perf_counter() - t
    load1 = (load_average() or [float('nan')])[0]
    out = {"name": name, "flags": flags, "wall_s": wall, "load": (load0, load1), "rc": r.returncode}
    if r.returncode != 0 or "\n{" not in r.stdout:
        tail = (r.stderr or r.stdout).strip().splitlines()
        out["error"] = tail[-1][:200] if tail else f"exit {r.returncode}"
        return out
    data = json.loads("{" + r.stdout.split("\n{", 1)[1])
    out.update(data["rows"][0], peak_gflops=data["peak_gflops"], peak_rss_mb=data["peak_rss_mb"])
    return out


GRADS_CODE = """
import sys
import jax
f64 = sys.argv[4] == "f64"
if f64:
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp, numpy as np
from flax import nnx
from iga_jax import config
from iga_jax.train.trainer import loss_fn
m = config.get_config(sys.argv[1]).model
model = m.create(0)
dt = np.float64 if f64 else np.float32
if f64:
    nnx.update(model, jax.tree.map(lambda v: v.astype(jnp.float64) if jnp.issubdtype(v.dtype, jnp.floating) else v, nnx.state(model)))
rng = np.random.default_rng(0)
b = int(sys.argv[2])
batch = {"vision": rng.normal(size=(b, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32).astype(dt),
         "text": rng.normal(size=(b, m.text_dim)).astype(np.float32).astype(dt),
         "target": rng.random((b, m.map_hw, m.map_hw)).astype(np.float32).astype(dt)}
loss, grads = nnx.jit(nnx.value_and_grad(loss_fn))(model, batch)
flat = {"/".join(map(str, k)): np.asarray(v) for k, v in nnx.to_flat_state(grads)}
np.savez(sys.argv[3], loss=np.asarray(loss), **flat)
"""


def grad_check(names: list[str], args, env: dict[str, str]) -> None:
    """Loss and parameter gradients of one batch under each flag set, against the same in float64.

    The reference is the same model, weights and batch in float64 (jax_enable_x64, no flags), so
    the table says which flag set is closer to the exact gradient, not only that they differ.
    Parameters whose exact gradient is ~0 (the head bias: a constant shift of every logit does not
    change a softmax over pixels) are left out; their float32 gradients are rounding noise.
    """
    import tempfile

    import numpy as np

    with tempfile.TemporaryDirectory() as d:
        out = {}
        for n in ["float64 reference", "baseline", *names]:
            flags = "" if n == "float64 reference" else CANDIDATES[n]
            row_env = {**env, **({"XLA_FLAGS": flags} if flags else {})}
            path = f"{d}/{len(out)}.npz"
            mode = "f64" if n == "float64 reference" else "f32"
            r = subprocess.run([sys.executable, "-c", GRADS_CODE, args.config, str(args.batch), path, mode], env=row_env,
                               capture_output=True, text=True, cwd=ROOT, timeout=args.timeout)
            if r.returncode != 0:
                print(f"{n}: failed: {(r.stderr or r.stdout).strip().splitlines()[-1][:200]}")
                continue
            with np.load(path, allow_pickle=False) as z:
                out[n] = {k: z[k].astype(np.float64) for k in z.files}
        ref = out.pop("float64 reference")
        top = max(float(np.abs(v).max()) for k, v in ref.items() if k != "loss")
        keys = [k for k, v in ref.items() if k != "loss" and float(np.abs(v).max()) > 1e-6 * top]
        print(f"\n{args.config}, batch {args.batch}: one batch's loss and gradients against float64 "
              f"({len(keys)} of {len(ref) - 1} parameters; left out: {', '.join(sorted(set(ref) - set(keys) - {'loss'}))})")
        print("| flags | loss rel. error | gradient rel. error, worst parameter | median over parameters |")
        print("|---|---|---|---|")
        for n, g in out.items():
            errs = {k: float(np.abs(g[k] - ref[k]).max() / np.abs(ref[k]).max()) for k in keys}
            worst = max(errs, key=errs.get)
            print(f"| {n} | {abs(float(g['loss'] - ref['loss'])) / abs(float(ref['loss'])):.1e} | "
                  f"{errs[worst]:.1e} ({worst}) | {float(np.median(list(errs.values()))):.1e} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="b32", help="registry config to train")
    p.add_argument("--batch", type=int, default=8, help="batch size")
    p.add_argument("--steps", type=int, default=4, help="timed train steps per row (median reported)")
    p.add_argument("--only", nargs="*", default=None, metavar="NAME", help=f"a subset of: {' '.join(CANDIDATES)}")
    p.add_argument("--rounds", type=int, default=1,
                   help="repeat the flag rows this many times, a baseline between rounds (baseline first and last always)")
    p.add_argument("--timeout", type=float, default=600, help="seconds allowed per row")
    p.add_argument("--json", action="store_true", help="also print the raw rows as JSON")
    p.add_argument("--grad-check", action="store_true",
                   help="instead of timing: compare the loss and gradients of one batch (--batch) under each flag set with no flags")
    args = p.parse_args()

    # IGA_XLA_DEFAULTS=0: `import iga_jax` must not add its default flags to the rows' XLA_FLAGS.
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    env["IGA_XLA_DEFAULTS"] = "0"
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    names = [n for n in CANDIDATES if n != "baseline" and (args.only is None or n in args.only)]
    known = known_flags(env)
    runnable = []
    for n in names:
        missing = [f for f in re.findall(r"--(xla_[a-z0-9_]+)=", CANDIDATES[n]) if f not in known]
        if missing:
            print(f"skipped {n}: this jaxlib does not know {', '.join(missing)}", flush=True)
        else:
            runnable.append(n)
    if args.grad_check:
        grad_check(runnable, args, env)
        return
    plan = ["baseline"]
    for _ in range(args.rounds):
        plan += [*runnable, "baseline"]
    print(f"{len(known)} XLA flags known to this jaxlib; {len(plan)} rows; {machine_line()}", flush=True)
    rows = []
    for i, n in enumerate(plan):
        row = run_row(n if i == 0 or n != "baseline" else "baseline (again)", CANDIDATES[n], args, env)
        rows.append(row)
        msg = row.get("error") or f"step {row['step_s']:.3f} s, compile {row['compile_s']:.2f} s"
        print(f"  [{i + 1}/{len(plan)}] {row['name']}: {msg} (load {row['load'][0]:.1f}->{row['load'][1]:.1f})", flush=True)

    base = [r["samples_per_s"] for r in rows if r["name"].startswith("baseline") and "error" not in r]
    ref = sum(base) / len(base)
    print(f"\n{args.config} train step, batch {args.batch}, {args.steps} timed steps per row, one process per row; "
          f"baseline spread {min(base) / max(base):.2f}x (slowest vs fastest of {len(base)} baseline rows)")
    print("| flags | XLA_FLAGS | compile (s) | step (s, median) | samples/s | vs baseline mean | loss | matmul peak (GFLOP/s) | load avg (start→end) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        flags = f"`{r['flags']}`" if r["flags"] else "(none)"
        la = f"{r['load'][0]:.1f}→{r['load'][1]:.1f}"
        if "error" in r:
            print(f"| {r['name']} | {flags} | failed: {r['error']} | | | | | | {la} |")
            continue
        loss = f"{r['loss']:.5f}" if "loss" in r else "—"
        print(f"| {r['name']} | {flags} | {r['compile_s']:.2f} | {r['step_s']:.3f} | {r['samples_per_s']:.2f} | "
              f"{r['samples_per_s'] / ref:.2f}x | {loss} | {r['peak_gflops']:.0f} | {la} |")
    if args.json:
        print(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
