"""The oneDNN kernel library's gate handlers (iga_gate_fwd / iga_gate_bwd) and kernel gradient
(iga_conv_dw), as in the working tree, against the same handlers from another git revision: one
process, interleaved round by round.

    python benchmarks/kernel_ab.py --against HEAD~1 --rounds 40

Both libraries are compiled with the working tree's toolchain and FLAGS (iga_jax/ops/onednn.py) and
registered under their own FFI target names, so one jitted call of each runs on the same buffers,
in the same process, alternating: the machine's state (noisy here) hits both alike. Reported per
shape: the median of each side, and their ratio (working tree / revision). The gate shapes are the
demo decoder's gated layers at batch 16: the x2 layers (phases 4) and the gated 1x layer (phases
1). The kernel-gradient shapes (DW_SHAPES) are b16's, b32's and the demo's 3x3 and folded 2x2
layers, and the 1x1 stem, which both revisions give to oneDNN's convolution, as a control.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from iga_jax.ops import onednn  # noqa: E402

# (name, batch, output height, width, channels O, phases): iga_gate_* see y [B, h+1, w+1, 4*O] for
# an x2 layer (its 2x2 folded convolution's output) and [B, H, W, O] for a 1x layer.
SHAPES = [("x2 96x96x32", 16, 96, 96, 32, 4), ("x2 48x48x64", 16, 48, 48, 64, 4), ("1x 24x24x128", 16, 24, 24, 128, 1)]


def build(source: Path, out: Path) -> Path:
    try:
        onednn.compile_library(source, out)
    except onednn.OneDNNUnavailable as e:
        sys.exit(f"kernel_ab: {e}")
    return out


# The kernel-gradient call (iga_conv_dw) at the decoders' 3x3 and folded 2x2 layers: (name, x, kernel, pad).
DW_SHAPES = [("b16 48x48 3x3 128>128", (8, 48, 48, 128), (3, 3, 128, 128), 1), ("b16 48x48 2x2 128>4*64", (8, 48, 48, 128), (2, 2, 128, 256), 1),
             ("b16 96x96 3x3 64>64", (8, 96, 96, 64), (3, 3, 64, 64), 1), ("b16 96x96 3x3 64>32", (8, 96, 96, 64), (3, 3, 64, 32), 1),
             ("b32 24x24 3x3 256>256", (8, 24, 24, 256), (3, 3, 256, 256), 1), ("b32 24x24 2x2 256>4*128", (8, 24, 24, 256), (2, 2, 256, 512), 1),
             ("demo 48x48 2x2 128>4*64 b16", (16, 48, 48, 128), (2, 2, 128, 256), 1), ("demo 96x96 3x3 32>32 b16", (16, 96, 96, 32), (3, 3, 32, 32), 1),
             ("1x1 stem 48x48 768>128", (8, 48, 48, 768), (1, 1, 768, 128), 0)]


def register(path: Path, tag: str) -> None:
    lib = ctypes.CDLL(str(path))
    for target in ("iga_gate_fwd", "iga_gate_bwd", "iga_conv_dw"):
        jax.ffi.register_ffi_target(f"{target}_{tag}", jax.ffi.pycapsule(getattr(lib, onednn.TARGETS[target])), platform="cpu")


def calls(tag: str, shape):
    _, b, h, w, o, phases = shape
    y_shape = (b, h // 2 + 1, w // 2 + 1, 4 * o) if phases == 4 else (b, h, w, o)
    d_shape = (b, h, w, o)
    f32 = lambda s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    fwd = jax.jit(lambda y, g: jax.ffi.ffi_call(f"iga_gate_fwd_{tag}", f32(d_shape))(y, g, phases=np.int64(phases)))
    bwd = jax.jit(lambda d, y, g: jax.ffi.ffi_call(f"iga_gate_bwd_{tag}", (f32(y_shape), f32((b, o))))(d, y, g, phases=np.int64(phases)))
    return y_shape, d_shape, fwd, bwd


def timed(fn, *args) -> float:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return (time.perf_counter() - t) * 1e3


def alternate(fns: dict, args: tuple, rounds: int) -> dict:
    """Median ms of each of fns' calls on `args`, all of them once per round, the order reversed every other round."""
    ms = {tag: [] for tag in fns}
    for r in range(rounds):
        for tag in (list(fns) if r % 2 == 0 else list(fns)[::-1]):
            ms[tag].append(timed(fns[tag], *args))
    return {tag: statistics.median(v) for tag, v in ms.items()}


def row(shape: str, pass_: str, med: dict, same: bool) -> dict:
    return {"shape": shape, "pass": pass_, "new_ms": round(med["new"], 3), "base_ms": round(med["base"], 3),
            "ratio": round(med["new"] / med["base"], 3), "same_values": same}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", default="HEAD", help="git revision whose iga_jax/ops/csrc/onednn_conv.cc is the baseline (default HEAD)")
    ap.add_argument("--rounds", type=int, default=40, help="timed rounds per shape and pass; each round runs both sides once, alternating which goes first")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{args.against}:iga_jax/ops/csrc/onednn_conv.cc"], capture_output=True, text=True, check=True).stdout
    except subprocess.CalledProcessError as e:
        sys.exit(f"kernel_ab: git show {args.against}:iga_jax/ops/csrc/onednn_conv.cc failed: {e.stderr.strip()}")
    with tempfile.TemporaryDirectory() as tmp:
        base_src = Path(tmp) / "onednn_conv.cc"
        base_src.write_text(src)
        register(build(onednn.SOURCE, Path(tmp) / "new.so"), "new")
        register(build(base_src, Path(tmp) / "base.so"), "base")
        rng = np.random.default_rng(0)
        rows = []
        for shape in SHAPES:
            y_shape, d_shape, *_ = calls("new", shape)
            y = jnp.asarray(rng.standard_normal(y_shape, np.float32))
            d = jnp.asarray(rng.standard_normal(d_shape, np.float32))
            g = jnp.asarray(rng.standard_normal((shape[1], shape[4]), np.float32))
            fwd, bwd = {}, {}
            for tag in ("new", "base"):
                fwd[tag], bwd[tag] = calls(tag, shape)[2:]
            # compiled and warmed here, and both sides' outputs compared
            outs = {tag: jax.tree.leaves((fwd[tag](y, g), bwd[tag](d, y, g))) for tag in ("new", "base")}
            same = all(float(jnp.max(jnp.abs(a - b))) <= 1e-5 for a, b in zip(outs["new"], outs["base"], strict=True))
            rows.append(row(shape[0], "fwd", alternate(fwd, (y, g), args.rounds), same))
            rows.append(row(shape[0], "bwd", alternate(bwd, (d, y, g), args.rounds), same))
        for name, xs, ks, pad in DW_SHAPES:
            x = jnp.asarray(rng.standard_normal(xs, np.float32))
            oh, ow = xs[1] + 2 * pad - ks[0] + 1, xs[2] + 2 * pad - ks[1] + 1
            d = jnp.asarray(rng.standard_normal((xs[0], oh, ow, ks[3]), np.float32))
            out = (jax.ShapeDtypeStruct(ks, jnp.float32), jax.ShapeDtypeStruct(ks[-1:], jnp.float32))
            fns = {tag: jax.jit(lambda x, d, tag=tag, pad=pad, out=out: jax.ffi.ffi_call(f"iga_conv_dw_{tag}", out)(x, d, pad=np.int64(pad)))
                   for tag in ("new", "base")}
            got = {tag: fn(x, d) for tag, fn in fns.items()}
            scale = float(jnp.abs(got["base"][0]).max())
            same = all(float(jnp.max(jnp.abs(a - b))) <= 1e-4 * max(scale, 1.0) for a, b in zip(got["new"], got["base"], strict=True))
            rows.append(row(name, "dw", alternate(fns, (x, d), args.rounds), same))
    meta = {"against": args.against, "rounds": args.rounds, "load_avg": [round(x, 2) for x in os.getloadavg()],
            "threads": os.environ.get("OMP_NUM_THREADS", "all cores")}
    if args.json:
        print(json.dumps({**meta, "rows": rows}))
        return 0
    print(f"working tree vs {args.against}, {args.rounds} interleaved rounds, load {meta['load_avg']}")
    print(f"{'shape':<28} {'pass':<4} {'tree ms':>8} {args.against[:10]:>10} {'ratio':>6}  same values")
    for r in rows:
        print(f"{r['shape']:<28} {r['pass']:<4} {r['new_ms']:>8.3f} {r['base_ms']:>10.3f} {r['ratio']:>6.3f}  {r['same_values']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
