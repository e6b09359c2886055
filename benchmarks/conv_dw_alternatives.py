"""The kernel gradient (dw) of the decoder's slow convolutions, computed every way we could think of.

    .venv/bin/python benchmarks/conv_dw_alternatives.py                 # both cores
    taskset -c 0 .venv/bin/python benchmarks/conv_dw_alternatives.py --only lax   # one core: how well lax's dw scales

For each layer shape (padded input [B, Hp, Wp, C], k x k kernel, O outputs: the narrow 96x96
layers of b16 and the demo, and two wide ones for contrast) it times, jitted, with the project's
XLA flags (`import iga_jax`), median of `--steps` calls, one after the other in one process:

  lax         autodiff's kernel gradient of the lax convolution (what the train step runs)
  split2/4/8  lax's, on the batch split into 2/4/8 parts, summed
  rows2/4     lax's, on 2/4 strips of rows (with the k-1 halo), summed
  taps        per tap (i, j): (dy^T . x[:, i:i+H, j:j+W])^T, row-major for YNNPACK (model.matmul's form)
  taps_einsum per tap: einsum('bhwc,bhwo->co'), XLA's choice of dot
  flat        conv_impl=shift's form: the padded map flattened to rows, a tap is a row offset
  im2col      the kh*kw shifted views concatenated, then one dot
  im2col_bmm  im2col per image, a batched dot over the batch, summed

and checks each against lax's to 1e-4 (relative). docs/BENCHMARKS.md (issue 17) has the run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's iga_jax, not an installed one

import iga_jax  # noqa: E402,F401  (the project's XLA flags, before jax starts its CPU backend)

SHAPES = [  # (B, Hp, Wp, C, k, O)
    (8, 98, 98, 64, 3, 64),  # b16 block2
    (8, 98, 98, 64, 3, 32),  # b16 / b32 block3
    (8, 98, 98, 32, 3, 32),  # demo block3
    (8, 50, 50, 128, 3, 128),  # b16 block0 (wide: lax is already fast here)
    (8, 26, 26, 256, 2, 512),  # b32 block1 folded
]


def variants(B, Hp, Wp, C, k, O):  # noqa: E741  (the layer's output channels)
    import jax
    import jax.numpy as jnp

    H, W = Hp - k + 1, Wp - k + 1
    conv = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))  # noqa: E731
    w0 = jnp.zeros((k, k, C, O))

    def lax(xp, dy):
        return jax.vjp(lambda w: conv(xp, w), w0)[1](dy)[0]

    def split(xp, dy, s):
        n = B // s
        return sum(lax(xp[i * n:(i + 1) * n], dy[i * n:(i + 1) * n]) for i in range(s))

    def rows(xp, dy, s):
        h = H // s
        return sum(jax.vjp(lambda w, i=i: conv(xp[:, i * h:i * h + h + k - 1], w), w0)[1](dy[:, i * h:(i + 1) * h])[0] for i in range(s))

    def taps(xp, dy):
        dyt = jax.lax.optimization_barrier(dy.reshape(-1, O).T)
        outs = [jnp.dot(dyt, xp[:, i:i + H, j:j + W, :].reshape(-1, C)) for i in range(k) for j in range(k)]
        return jnp.stack(outs).reshape(k, k, O, C).swapaxes(2, 3)

    def taps_einsum(xp, dy):
        return jnp.stack([jnp.einsum("bhwc,bhwo->co", xp[:, i:i + H, j:j + W, :], dy) for i in range(k) for j in range(k)]).reshape(k, k, C, O)

    def flat(xp, dy):
        n = B * Hp * Wp
        dyp = jnp.pad(dy, ((0, 0), (0, Hp - H), (0, Wp - W), (0, 0))).reshape(n, O)
        x = xp.reshape(n, C)
        dyt = jax.lax.optimization_barrier(dyp.T)
        outs = [jnp.dot(dyt, jnp.pad(x[d:], ((0, d), (0, 0)))) for d in (i * Wp + j for i in range(k) for j in range(k))]
        return jnp.stack(outs).reshape(k, k, O, C).swapaxes(2, 3)

    def cols(xp):
        return jnp.concatenate([xp[:, i:i + H, j:j + W, :] for i in range(k) for j in range(k)], -1)

    def im2col(xp, dy):
        dyt = jax.lax.optimization_barrier(dy.reshape(-1, O).T)
        return jnp.dot(dyt, cols(xp).reshape(-1, k * k * C)).T.reshape(k, k, C, O)

    def im2col_bmm(xp, dy):
        dyt = jax.lax.optimization_barrier(jnp.swapaxes(dy.reshape(B, H * W, O), 1, 2))
        dw = jax.lax.dot_general(dyt, cols(xp).reshape(B, H * W, k * k * C), (((2,), (1,)), ((0,), (0,))))
        return dw.sum(0).T.reshape(k, k, C, O)

    out = {"lax": lax, "taps": taps, "taps_einsum": taps_einsum, "flat": flat, "im2col": im2col, "im2col_bmm": im2col_bmm}
    for s in (2, 4, 8):
        if B % s == 0:
            out[f"split{s}"] = lambda a, b, s=s: split(a, b, s)
    for s in (2, 4):
        if H % s == 0:
            out[f"rows{s}"] = lambda a, b, s=s: rows(a, b, s)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=9, help="timed calls per variant (median reported)")
    ap.add_argument("--only", nargs="*", default=None, help="variants to run (default: all)")
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np
    from conv_layers import median_ms  # this script's folder is on sys.path

    rng = np.random.default_rng(0)
    print("| layer (B, Hp, Wp, C, k, O) | GFLOP | " + " | ".join(["variant ms (GFLOP/s, speed vs lax)"]) + " |")
    print("|---|---|---|")
    for shape in SHAPES:
        B, Hp, Wp, C, k, O = shape  # noqa: E741
        xp = jnp.asarray(rng.standard_normal((B, Hp, Wp, C), np.float32))
        dy = jnp.asarray(rng.standard_normal((B, Hp - k + 1, Wp - k + 1, O), np.float32))
        g = 2 * B * (Hp - k + 1) * (Wp - k + 1) * C * O * k * k / 1e9
        fns = {n: jax.jit(f) for n, f in variants(*shape).items() if args.only is None or n in args.only or n == "lax"}
        ref = fns["lax"](xp, dy)
        ms = {}
        for name, f in fns.items():
            got = f(xp, dy)
            err = float(jnp.abs(got - ref).max() / jnp.abs(ref).max())
            if not err < 1e-4:
                raise SystemExit(f"conv_dw_alternatives: {name} on {shape} differs from lax's gradient by {err:.2g}")
            ms[name] = median_ms(lambda f=f, xp=xp, dy=dy: jax.block_until_ready(f(xp, dy)), args.steps)
        cells = ", ".join(f"{n} {v:.1f} ({g / v * 1e3:.0f}, {ms['lax'] / v:.2f}x)" for n, v in ms.items())
        print(f"| {shape} | {g:.2f} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
