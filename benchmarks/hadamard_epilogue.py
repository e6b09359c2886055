"""Fusing the Hadamard product into the conv epilogue: where XLA:CPU puts it, and what moving it costs.

    .venv/bin/python benchmarks/hadamard_epilogue.py                      # b32, batch 8
    .venv/bin/python benchmarks/hadamard_epilogue.py --config b16 --batch 8 --rounds 3

The paper's fusion is x <- ReLU(conv(x) + b) * Dense(g) at three consecutive blocks. Three ways to
pay for the product, timed as the full train step (forward + backward + AdamW), interleaved round
by round so that load on this shared machine hits all alike:

  mult   the model as shipped: XLA fuses bias-add, ReLU and the gate multiply into one loop over
         the conv output (the HLO check below proves it), i.e. the product already rides in the
         conv's elementwise epilogue; what it cannot do is run inside the conv kernel itself.
  fold   the gate folded into the *next* layer's kernel instead: conv(ReLU(z) * g, W) equals
         conv(ReLU(z), W * g[:, None]) per sample (zero padding is unchanged by the scaling), so
         the multiply on the [B, H, W, C] activation disappears and becomes a per-sample [3, 3, C, O]
         kernel scale: a grouped conv with B groups (vmap over the batch).
  ynn    mult, compiled with the YNNPACK fusion types dot,eltwise,individual_convolution: XLA:CPU
         then hands conv -> bias -> ReLU -> gate multiply to YNNPACK as one library fusion, so the
         product runs in the conv's epilogue inside the library (the HLO check shows it).
  none   no fusion at all: the lower bound of what any fusion of the product could save.
  mult-noflag  mult without iga-jax's default XLA flag (the YNNPACK dot fusion), for reference.

mult, fold and none run with the shipped default flag (iga_jax/__init__.py: ynn_fusion_type=dot).

Each variant runs in its own subprocess (XLA_FLAGS is read once, when jax starts).

The script checks that fold computes the same function as mult (forward, to 1e-4) before timing.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402
from iga_jax.train.trainer import make_optimizer  # noqa: E402

from iga_jax import config as config_lib  # noqa: E402
from iga_jax import model as model_lib  # noqa: E402
from iga_jax import ops  # noqa: E402
from iga_jax.loss import cross_entropy  # noqa: E402


def _conv_per_sample(x: jax.Array, kernel: jax.Array, bias: jax.Array, factor: int, impl: str) -> jax.Array:
    """One block's conv with a per-sample kernel [B, kh, kw, C, O] (vmapped: a grouped conv)."""

    def one(xi, ki):
        xi = xi[None]
        if factor == 2 and impl == "subpixel":
            return ops.upsample2_conv3x3(xi, ki, bias)[0]
        xi = model_lib.upsample_nearest(xi, factor)
        y = jax.lax.conv_general_dilated(xi, ki, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return (y + bias)[0]

    return jax.vmap(one)(x, kernel)


def forward_fold(m: model_lib.IGANet, vision: jax.Array, text: jax.Array) -> jax.Array:
    """IGANet with fusion=mult, each gate folded into the following layer's kernel (same function)."""
    x = jax.nn.relu(m.stem(vision))
    gate = None  # [B, C] gate still to apply to x's channels, folded into the next conv
    for i, (conv, factor) in enumerate(zip(m.blocks, m.upsample, strict=True)):
        if gate is None:
            if factor == 2 and m.upsample_impl == "subpixel":
                x = jax.nn.relu(ops.upsample2_conv3x3(x, conv.kernel[...], conv.bias[...]))
            else:
                x = jax.nn.relu(conv(model_lib.upsample_nearest(x, factor)))
        else:
            k = conv.kernel[...][None] * gate[:, None, None, :, None]
            x = jax.nn.relu(_conv_per_sample(x, k, conv.bias[...], factor, m.upsample_impl))
        gate = m.fusers[m.fused.index(i)].gate(text) if i in m.fused else None
    if gate is not None:  # the last block was fused: fold into the 1x1 head
        k = m.head.kernel[...][None] * gate[:, None, None, :, None]
        return _conv_per_sample(x, k, m.head.bias[...], 1, m.upsample_impl)[..., 0]
    return m.head(x)[..., 0]


def make_step(forward):
    # The trainer's loss, through the variant's forward pass.
    def loss_fn(model, batch):
        return cross_entropy(forward(model, batch["vision"], batch["text"]), batch["target"]).mean()

    @nnx.jit(donate_argnums=(0, 1))
    def step(model, optimizer, batch):
        loss, grads = nnx.value_and_grad(loss_fn)(model, batch)
        optimizer.update(model, grads)
        return loss

    return step


# Every variant runs with explicit XLA_FLAGS (IGA_XLA_DEFAULTS=0): the shipped default is the
# YNNPACK dot fusion (iga_jax/__init__.py); "ynn" adds its eltwise fusion so that bias, ReLU and
# the gate multiply join the library fusion; "mult-noflag" is the model without any flag.
YNN_DOT = "--xla_cpu_experimental_ynn_fusion_type=dot"
YNN_ELTWISE = "--xla_cpu_experimental_ynn_fusion_type=dot,eltwise,individual_convolution"
FLAGS = {"mult": YNN_DOT, "fold": YNN_DOT, "none": YNN_DOT, "ynn": YNN_ELTWISE, "mult-noflag": ""}


def hlo_gate_placement(hlo: str) -> dict[str, int]:
    """Where the gate multiplies (x * broadcast(g [B, C]) over dims {0, 3}) sit in optimised HLO.

    Counts them inside a fusion that also holds a convolution (the product is in the conv's
    epilogue) or inside an elementwise loop fusion (one extra pass over the conv output, shared
    with bias-add and ReLU).
    """
    bodies = {m.group(1): m.group(2) for m in re.finditer(r"^(%[\w.\-]+) [^\n]*\{\n(.*?)\n\}", hlo, re.S | re.M)}
    entry = hlo[hlo.index("ENTRY"):]
    gate = re.compile(r"broadcast\([^)]*\), dimensions=\{0,3\}")
    out = {"in_conv_fusion": 0, "in_loop_fusion": 0}
    for line in entry.splitlines():
        called = re.search(r"calls=(%[\w.\-]+)", line)
        if " fusion(" in line and called:
            body = bodies.get(called.group(1), "")
            n = sum(1 for b in body.splitlines() if " multiply(" in b and any(
                gate.search(x) and x.split("=")[0].strip() in b for x in body.splitlines()))
            if n:
                out["in_conv_fusion" if "convolution(" in body else "in_loop_fusion"] += n
    out["convolutions_total"] = len(re.findall(r" convolution\(", hlo))
    return out


def run_one(variant: str, config: str, batch: int, steps: int) -> dict:
    """Compile and time one variant in this process (XLA_FLAGS already set by the parent)."""
    cfg = config_lib.get_config(config)
    m = cfg.model
    rng = np.random.default_rng(0)
    data = {
        "vision": rng.normal(size=(batch, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32),
        "text": rng.normal(size=(batch, m.text_dim)).astype(np.float32),
        "target": rng.dirichlet(np.ones(m.map_hw * m.map_hw), batch).reshape(batch, m.map_hw, m.map_hw).astype(np.float32),
    }
    model = config_lib.apply_overrides(cfg, ["model.fusion=none"] if variant == "none" else []).model.create(0)
    out_flags = os.environ.get("XLA_FLAGS", "")
    fwd = forward_fold if variant == "fold" else (lambda mm, v, t: mm(v, t))
    out: dict = {"variant": variant, "xla_flags": out_flags}
    if variant != "none":
        # Same function: every variant must reproduce the shipped model's logits.
        got = np.asarray(nnx.jit(fwd)(model, data["vision"], data["text"]))
        base = np.asarray(nnx.jit(lambda mm, v, t: mm(v, t))(model, data["vision"], data["text"]))
        out["rel_err_vs_mult"] = float(np.abs(got - base).max() / max(1e-12, np.abs(base).max()))
        out["hlo"] = hlo_gate_placement(nnx.jit(fwd).lower(model, data["vision"], data["text"]).compile().as_text())
    s, c = time_variant(model, cfg, fwd, data, steps)
    out.update(step_s=s, first_step_s=c)
    return out


def time_variant(model, cfg: config_lib.Config, fwd, data: dict, steps: int) -> tuple[float, float]:
    optimizer = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
    step = make_step(fwd)
    t = time.perf_counter()
    float(step(model, optimizer, data))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        float(step(model, optimizer, data))
        times.append(time.perf_counter() - t)
    return statistics.median(times), compile_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="b32", help="registry config (its fusion must be mult)")
    ap.add_argument("--batch", type=int, default=8, help="train batch size")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds over the variants (median reported)")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per variant and round")
    ap.add_argument("--variants", nargs="+", default=list(FLAGS), choices=list(FLAGS), help="variants to time")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: run one variant, print JSON
    ap.add_argument("--json", action="store_true", help="also print the raw numbers as JSON")
    args = ap.parse_args()
    if args.one:
        print("RESULT " + json.dumps(run_one(args.one, args.config, args.batch, args.steps)), flush=True)
        return

    print(f"load average before: {os.getloadavg()[0]:.1f}", flush=True)
    runs: dict[str, list[dict]] = {v: [] for v in args.variants}
    for r in range(args.rounds):
        for v in args.variants:
            env = {**os.environ, "XLA_FLAGS": FLAGS[v], "IGA_XLA_DEFAULTS": "0"}
            cmd = [sys.executable, __file__, "--one", v, "--config", args.config, "--batch", str(args.batch), "--steps", str(args.steps)]
            p = subprocess.run(cmd, env=env, capture_output=True, text=True)
            line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
            if p.returncode or not line:
                raise SystemExit(f"variant {v} failed (rc {p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
            res = json.loads(line[0][7:])
            if res.get("rel_err_vs_mult", 0) > 1e-4:
                raise SystemExit(f"variant {v} computes another function: relative error {res['rel_err_vs_mult']:.1e}")
            runs[v].append(res)
            print(f"round {r + 1} {v}: {res['step_s']:.3f} s/step", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    for v in args.variants:
        if "hlo" in runs[v][0]:
            print(f"{v}: gate multiplies {json.dumps(runs[v][0]['hlo'])}, max rel. error vs mult {runs[v][0]['rel_err_vs_mult']:.1e}")
    base = statistics.median(x["step_s"] for x in runs[args.variants[0]])
    print(f"\n| {args.config}, batch {args.batch} | step (s, median) | rounds | samples/s | vs {args.variants[0]} | first step incl. compile (s) |")
    print("|---|---|---|---|---|---|")
    for v in args.variants:
        s = statistics.median(x["step_s"] for x in runs[v])
        rs = [round(x["step_s"], 3) for x in runs[v]]
        first = statistics.median(x["first_step_s"] for x in runs[v])
        print(f"| {v} | {s:.3f} | {rs} | {args.batch / s:.2f} | {base / s:.2f}x | {first:.1f} |")
    if args.json:
        print(json.dumps(runs, indent=2))


if __name__ == "__main__":
    main()
