"""The oneDNN kernel gradient (iga_conv_dw: oneDNN's jit:avx2 on this CPU) against the same gradient
as one oneDNN sgemm per kernel tap over row-padded flattened maps, on b16's layers at batch 8.

    python benchmarks/conv_dw_sgemm.py [--rounds 21]

Why: in b16 batch 8's step the kernel gradients run at ~75-80 GFLOP/s, half the forward
convolutions' rate, and they are ~45% of the step (step_profile.py). With x and dy zero-padded to
one [N, H+2p, W+2p, .] layout, tap (i, j)'s gradient is one GEMM, x_flat[off:]^T . dy_flat with
off = i (W+2p) + j, and no im2col copy. `dnnl_sgemm`, from the same libdnnl, is called through
ctypes. The padding is numpy's (single-threaded) and is counted. The two sides alternate, and each
is reported as the median of --rounds.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from iga_jax.ops import onednn  # noqa: E402

# (x [N, H, W, C], kernel [kh, kw, C, O], pad): b16's 1x layer, its x2 (folded) layer and its 96x96 layers.
LAYERS = [((8, 48, 48, 128), (3, 3, 128, 128), 1), ((8, 48, 48, 128), (2, 2, 128, 256), 1),
          ((8, 96, 96, 64), (3, 3, 64, 64), 1), ((8, 96, 96, 64), (3, 3, 64, 32), 1)]


def _sgemm():
    fn = ctypes.CDLL(str(onednn._toolchain()[2])).dnnl_sgemm
    i64, f32, ptr = ctypes.c_int64, ctypes.c_float, ctypes.c_void_p
    fn.argtypes = [ctypes.c_char, ctypes.c_char, i64, i64, i64, f32, ptr, i64, ptr, i64, f32, ptr, i64]
    return fn


def dw_taps(sgemm, x: np.ndarray, dy: np.ndarray, kh: int, kw: int, pad: int) -> np.ndarray:
    n, h, w, c = x.shape
    _, oh, ow, o = dy.shape
    hp, wp = h + 2 * pad, w + 2 * pad
    xp = np.zeros((n, hp, wp, c), np.float32)
    xp[:, pad : pad + h, pad : pad + w] = x
    dp = np.zeros((n, hp, wp, o), np.float32)
    dp[:, :oh, :ow] = dy  # top-left: output (h, w) reads x_pad (h + i, w + j)
    xf, df = xp.reshape(-1, c), dp.reshape(-1, o)
    out = np.zeros((kh, kw, c, o), np.float32)
    for i in range(kh):
        for j in range(kw):
            off = i * wp + j
            sgemm(b"T", b"N", c, o, xf.shape[0] - off, 1.0, xf[off:].ctypes.data, c, df.ctypes.data, o, 0.0, out[i, j].ctypes.data, o)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=21, help="timed rounds per layer, both sides once per round")
    args = ap.parse_args()
    sgemm = _sgemm()
    rng = np.random.default_rng(0)
    print(f"load {os.getloadavg()[0]:.2f}; {args.rounds} alternating rounds, medians")
    print("| x | kernel | oneDNN dw (ms, GFLOP/s) | sgemm per tap (ms, GFLOP/s) | taps / oneDNN | max rel. diff |")
    print("|---|---|---|---|---|---|")
    for xs, ks, pad in LAYERS:
        x = rng.standard_normal(xs, np.float32)
        oh = xs[1] + 2 * pad - ks[0] + 1
        dy = rng.standard_normal((xs[0], oh, oh, ks[3]), np.float32)
        xj, dyj = jnp.asarray(x), jnp.asarray(dy)
        f = jax.jit(lambda x, d, ks=ks, pad=pad: onednn._call("iga_conv_dw", [ks, ks[-1:]], x, d, pad=pad)[0])
        ref = np.asarray(f(xj, dyj))
        err = float(np.abs(ref - dw_taps(sgemm, x, dy, ks[0], ks[1], pad)).max() / np.abs(ref).max())
        a, b = [], []
        for _ in range(args.rounds):
            t = time.perf_counter()
            jax.block_until_ready(f(xj, dyj))
            a.append(time.perf_counter() - t)
            t = time.perf_counter()
            dw_taps(sgemm, x, dy, ks[0], ks[1], pad)
            b.append(time.perf_counter() - t)
        ma, mb = statistics.median(a), statistics.median(b)
        gf = 2 * xs[0] * oh * oh * ks[0] * ks[1] * ks[2] * ks[3] / 1e9
        print(f"| {xs} | {ks} | {1e3 * ma:.1f}, {gf / ma:.0f} | {1e3 * mb:.1f}, {gf / mb:.0f} | {mb / ma:.2f} | {err:.1e} |")


if __name__ == "__main__":
    main()
