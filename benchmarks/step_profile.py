"""Where the JAX train step's time goes, per XLA:CPU thunk (fusion, dot, convolution, copy).

    .venv/bin/python benchmarks/step_profile.py --config b32 --batch 32 --steps 3 [OVERRIDE ...]

Compiles train/trainer.py's `train_step` for the config (plus `section.field=value` overrides,
e.g. model.conv_impl=patches), warms it up, then records `--steps` steps with jax.profiler
(XLA's per-thunk TraceMe events, `--xla_cpu_enable_xprof_traceme`) and reads the trace back
with jax.profiler.ProfileData; an asynchronous thunk (XLA's convolutions, YNNPACK fusions) counts
from its launch to its "end:" event, so those may overlap other thunks and the sum can exceed
the wall time. Each thunk is matched to its instruction in the optimised HLO
(`compiled.as_text()`): what it is (a YNNPACK dot fusion, an XLA convolution, a loop fusion, a
copy), its result shape, its FLOPs for dots and convolutions (from the shapes), and so its own
GFLOP/s. Prints the thunks by total time per step, and the time per kind. `--dump DIR` also
writes the optimised HLO there.
"""

from __future__ import annotations

import argparse
import collections
import glob
import math
import os
import re
import sys
import tempfile
import time

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # this checkout's iga_jax, not an installed one

import jax  # noqa: E402
from _timing import load_line  # noqa: E402  (this script's folder is on sys.path)
from flax import nnx  # noqa: E402
from train_throughput import inputs  # noqa: E402

from iga_jax import config as config_lib  # noqa: E402
from iga_jax.train.trainer import make_optimizer, train_step  # noqa: E402

_SHAPE = re.compile(r"(f32|bf16|f16|s32|pred|u8)\[([0-9,]*)\]")


def _dims(s: str) -> list[int]:
    return [int(d) for d in s.split(",") if d]


def parse_hlo(text: str) -> tuple[dict[str, str], dict[str, list[str]]]:
    """(instruction name -> its line, computation name -> its lines) of an HLO module's text."""
    instrs, comps, cur = {}, {}, None
    for line in text.splitlines():
        m = re.match(r"(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$", line)  # a computation's header starts the line
        if m:
            cur = m.group(1)
            comps[cur] = []
            continue
        m = re.match(r"\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$", line)
        if m and cur is not None:
            instrs[m.group(1)] = m.group(2)
            comps[cur].append(m.group(2))
    return instrs, comps


def _operand_dims(body: str, i: int, instrs: dict[str, str]) -> list[int]:
    """Dims of the i-th operand of an instruction line (operands are printed by name only)."""
    args = re.search(r"\b(?:dot|convolution)\(([^)]*)\)", body).group(1).split(",")
    name = args[i].strip().lstrip("%")
    shape = _SHAPE.search(instrs.get(name, ""))
    return _dims(shape.group(2)) if shape else []


def op_flops(body: str, instrs: dict[str, str]) -> float:
    """FLOPs of one dot or convolution instruction line (0 for anything else)."""
    shape = _SHAPE.search(body)
    if not shape:
        return 0.0
    out = _dims(shape.group(2))
    if re.search(r"\bdot\(", body):
        lhs = _operand_dims(body, 0, instrs)
        m = re.search(r"lhs_contracting_dims=\{([0-9,]*)\}", body)
        k = math.prod(lhs[int(i)] for i in m.group(1).split(",") if i) if m and lhs else 0
        return 2.0 * math.prod(out) * k
    if re.search(r"\bconvolution\(", body):
        rhs = _operand_dims(body, 1, instrs)
        m = re.search(r"dim_labels=\w+_(\w+)->", body)
        if not m or not rhs:
            return 0.0
        # e.g. 01io: spatial dims, input feature i, output feature o; FLOPs = 2 x outputs x taps x inputs
        return 2.0 * math.prod(out) * math.prod(rhs[j] for j, ch in enumerate(m.group(1)) if ch != "o")
    return 0.0


def describe(name: str, instrs: dict[str, str], comps: dict[str, list[str]]) -> tuple[str, str, float]:
    """(kind, result shape, FLOPs) of a thunk's HLO instruction."""
    body = instrs.get(name, "")
    shape = _SHAPE.search(body)
    shape = f"{shape.group(1)}[{shape.group(2)}]" if shape else "?"
    called = re.search(r"calls=%?([\w.\-]+)", body)
    inner = comps.get(called.group(1), []) if called else [body]
    ops = collections.Counter(m.group(1) for line in inner for m in [re.search(r"\s([a-z\-]+)\(", line)] if m)
    flops = sum(op_flops(line, instrs) for line in inner)
    heavy = [o for o in ("dot", "convolution", "reduce", "reduce-window", "transpose", "concatenate", "pad", "slice", "copy") if ops.get(o)]
    if name.startswith("ynn_fusion"):
        kind = "ynn fusion (" + ",".join(heavy[:3]) + ")"
    elif "convolution" in ops:
        kind = "XLA convolution"
    elif "dot" in ops:
        kind = "XLA dot"
    else:
        kind = "loop/other (" + ",".join(heavy[:3]) + ")" if heavy else "elementwise"
    return kind, shape, flops


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="b32")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=3, help="profiled steps (after 2 warm-up steps)")
    p.add_argument("--top", type=int, default=25, help="thunks listed (by time)")
    p.add_argument("--dump", default=None, help="write the optimised HLO of the train step to DIR/train_step.hlo")
    p.add_argument("overrides", nargs="*", metavar="OVERRIDE")
    args = p.parse_args()

    cfg = config_lib.get_config(args.config, args.overrides)
    m = cfg.model
    model = m.create(0)
    optimizer = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
    data = inputs(m, args.batch)  # the batch train_throughput.py times
    compiled = train_step.lower(model, optimizer, data).compile()
    hlo = compiled.as_text()
    total_flops = float(compiled.cost_analysis().get("flops", float("nan")))
    if args.dump:
        os.makedirs(args.dump, exist_ok=True)
        with open(os.path.join(args.dump, "train_step.hlo"), "w") as f:
            f.write(hlo)
    instrs, comps = parse_hlo(hlo)
    for _ in range(2):
        float(train_step(model, optimizer, data)[0])
    trace = tempfile.mkdtemp(prefix="step-profile-")
    jax.profiler.start_trace(trace)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        float(train_step(model, optimizer, data)[0])
    wall = (time.perf_counter() - t0) / args.steps
    jax.profiler.stop_trace()

    from jax.profiler import ProfileData

    pd = ProfileData.from_file(sorted(glob.glob(os.path.join(trace, "**", "*.xplane.pb"), recursive=True))[-1])
    # A thunk's event covers its launch; an asynchronous one (convolutions, library fusions) ends
    # at its "end: NAME" event, possibly on another thread. Its time is launch start -> that end.
    starts, ends = collections.defaultdict(list), collections.defaultdict(list)
    for plane in pd.planes:
        for line in plane.lines:
            for e in line.events:
                stats = dict(e.stats)
                if stats.get("hlo_module") == "jit_train_step" and "hlo_op" in stats:
                    starts[stats["hlo_op"]].append((e.start_ns, e.start_ns + e.duration_ns))
                elif e.name.startswith("end: "):
                    ends[e.name[5:]].append(e.start_ns + e.duration_ns)
    per_op = {}
    for name, spans in starts.items():
        spans.sort()
        done = sorted(ends.get(name, []))
        total = 0.0
        for t0, t1 in spans:
            later = [t for t in done if t >= t0]
            total += max(t1, later[0] if later else t1) - t0
            if later:
                done.remove(later[0])
        per_op[name] = total / 1e6 / args.steps
    busy = sum(per_op.values())
    print(f"{args.config} batch {args.batch} {' '.join(args.overrides)}: step {wall * 1e3:.0f} ms wall, thunks {busy:.0f} ms "
          f"(launch to end, summed; asynchronous thunks overlap others), XLA cost analysis {total_flops / 1e9:.1f} GFLOP, "
          f"{load_line()}")
    kinds = collections.defaultdict(lambda: [0.0, 0.0, 0])
    rows = []
    for name, ms in per_op.items():
        kind, shape, flops = describe(name, instrs, comps)
        k = kinds[kind.split(" (")[0]]
        k[0] += ms
        k[1] += flops
        k[2] += 1
        rows.append((ms, name, kind, shape, flops))
    print("| kind | thunks | ms/step | share | GFLOP | GFLOP/s |")
    print("|---|---|---|---|---|---|")
    for kind, (ms, flops, n) in sorted(kinds.items(), key=lambda kv: -kv[1][0]):
        rate = f"{flops / ms / 1e6:.0f}" if flops else ""
        print(f"| {kind} | {n} | {ms:.1f} | {100 * ms / busy:.0f}% | {flops / 1e9:.2f} | {rate} |")
    print("\n| thunk | kind | result | ms/step | share | GFLOP | GFLOP/s |\n|---|---|---|---|---|---|---|")
    for ms, name, kind, shape, flops in sorted(rows, reverse=True)[: args.top]:
        rate = f"{flops / ms / 1e6:.0f}" if flops else ""
        print(f"| {name} | {kind} | {shape} | {ms:.1f} | {100 * ms / busy:.0f}% | {flops / 1e9:.2f} | {rate} |")


if __name__ == "__main__":
    main()
