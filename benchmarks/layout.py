"""Memory layout of the decoder's activations: NHWC (what iga_jax.model uses) against NCHW.

    .venv/bin/python benchmarks/layout.py                     # b32, batch 8
    .venv/bin/python benchmarks/layout.py --config b16 --batch 8 --rounds 3

The same decoder (a registry config's widths, nearest-repeat upsampling, Hadamard fusion, 1x1
head, pixel-wise cross-entropy) written twice as a pure function of one parameter tree: once
with activations [B, H, W, C] and HWIO kernels, once with [B, C, H, W] and OIHW kernels (the
vision features transposed once at the input, as an NCHW pipeline would store them). Both get
the same parameters and batch; the script checks they compute the same loss and gradients
before timing the jitted value-and-grad step, interleaved round by round. The XLA flags are
the shipped defaults (`import iga_jax`).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import iga_jax  # noqa: E402,F401  (sets the default XLA flags before jax starts)
from iga_jax import config as config_lib  # noqa: E402
from iga_jax.loss import cross_entropy  # noqa: E402

DN = {"NHWC": ("NHWC", "HWIO", "NHWC"), "NCHW": ("NCHW", "OIHW", "NCHW")}


def init_params(m: config_lib.ModelConfig, seed: int = 0) -> dict:
    """HWIO kernels; the NCHW function transposes them to OIHW inside (free: done once per step)."""
    rng = np.random.default_rng(seed)
    chans = (m.stem_width, *m.widths)

    def k(shape):
        return jnp.asarray(rng.normal(size=shape) * (2.0 / np.prod(shape[:-1])) ** 0.5, jnp.float32)

    return {
        "stem": k((1, 1, m.feat_dim, m.stem_width)),
        "blocks": [k((3, 3, chans[i], chans[i + 1])) for i in range(len(m.widths))],
        "bias": [jnp.zeros(c, jnp.float32) for c in chans[1:]],
        "gates": [k((m.text_dim, m.widths[i])) for i in m.fuse_blocks],
        "head": k((1, 1, m.widths[-1], 1)),
    }


def forward(params: dict, vision: jax.Array, text: jax.Array, m: config_lib.ModelConfig, layout: str) -> jax.Array:
    nchw = layout == "NCHW"
    hw = (2, 3) if nchw else (1, 2)

    def conv(x, kern):
        if nchw:
            kern = jnp.transpose(kern, (3, 2, 0, 1))
        return jax.lax.conv_general_dilated(x, kern, (1, 1), "SAME", dimension_numbers=DN[layout])

    def per_channel(v):  # [B, C] or [C] broadcast along the channel axis
        return v[:, :, None, None] if nchw else v[:, None, None, :]

    x = jnp.transpose(vision, (0, 3, 1, 2)) if nchw else vision
    x = jax.nn.relu(conv(x, params["stem"]))
    for i, (kern, b, f) in enumerate(zip(params["blocks"], params["bias"], m.upsample, strict=True)):
        if f > 1:
            x = jnp.repeat(jnp.repeat(x, f, axis=hw[0]), f, axis=hw[1])
        x = jax.nn.relu(conv(x, kern) + per_channel(b[None]))
        if i in m.fuse_blocks:
            g = 1.0 + text @ params["gates"][m.fuse_blocks.index(i)]
            x = x * per_channel(g)
    y = conv(x, params["head"])
    return y[:, 0] if nchw else y[..., 0]


def loss(params, batch, m, layout):
    return cross_entropy(forward(params, batch["vision"], batch["text"], m, layout), batch["target"]).mean()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="b32", help="registry config whose decoder shape is used")
    ap.add_argument("--batch", type=int, default=8, help="batch size")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (median reported)")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per layout and round")
    args = ap.parse_args()

    m = config_lib.get_config(args.config).model
    rng = np.random.default_rng(0)
    batch = {
        "vision": rng.normal(size=(args.batch, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32),
        "text": rng.normal(size=(args.batch, m.text_dim)).astype(np.float32) * 0.05,
        "target": rng.dirichlet(np.ones(m.map_hw * m.map_hw), args.batch).reshape(args.batch, m.map_hw, m.map_hw).astype(np.float32),
    }
    params = init_params(m)
    steps = {lay: jax.jit(jax.value_and_grad(lambda p, bt, lay=lay: loss(p, bt, m, lay))) for lay in DN}
    compile_s = {}
    outs = {}
    for lay, fn in steps.items():
        t = time.perf_counter()
        outs[lay] = jax.block_until_ready(fn(params, batch))
        compile_s[lay] = time.perf_counter() - t
    (la, ga), (lb, gb) = outs["NHWC"], outs["NCHW"]
    gerr = max(float(jnp.abs(x - y).max() / (jnp.abs(x).max() + 1e-12)) for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True))
    if abs(float(la) - float(lb)) > 1e-4 * abs(float(la)) or gerr > 1e-3:
        raise SystemExit(f"the layouts disagree: loss {float(la)} vs {float(lb)}, gradient rel. error {gerr:.1e}")
    print(f"load average before: {os.getloadavg()[0]:.1f}; same loss ({float(la):.5f}), gradients to {gerr:.1e}", flush=True)
    times: dict[str, list[float]] = {lay: [] for lay in DN}
    for _ in range(args.rounds):
        for lay, fn in steps.items():
            ts = []
            for _ in range(args.steps):
                t = time.perf_counter()
                jax.block_until_ready(fn(params, batch))
                ts.append(time.perf_counter() - t)
            times[lay].append(statistics.median(ts))
    print(f"load average after: {os.getloadavg()[0]:.1f}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    base = statistics.median(times["NHWC"])
    print(f"\n| {args.config}, batch {args.batch}, value_and_grad | step (s, median) | rounds | samples/s | NHWC/this | compile (s) |")
    print("|---|---|---|---|---|---|")
    for lay in DN:
        s = statistics.median(times[lay])
        print(f"| {lay} | {s:.3f} | {[round(x, 3) for x in times[lay]]} | {args.batch / s:.2f} | {base / s:.2f}x | {compile_s[lay]:.1f} |")


if __name__ == "__main__":
    main()
