"""Each convolution of the decoder's train step, alone: JAX (XLA:CPU) against PyTorch (oneDNN).

    .venv/bin/python benchmarks/conv_layers.py --configs b16 b32 demo --batch 8 [--reps 3] [--json]

For every convolution the train step computes (the 1x1 stem, each 3x3 block, each x2 block as the
folded 2x2 conv of `iga_jax.model.upsample2_conv3x3`, the 1x1 head), at the shapes of that config
and batch, this times the three passes separately:

  fwd  y = conv(x, w)
  dx   the input gradient (what the previous layer receives)
  dw   the kernel gradient (what the optimiser receives)

in JAX (jitted, the project's XLA flags from `import iga_jax`; `iga_jax.ops.reference.conv2d`'s lax path,
XLA's own convolution, and its onednn path, the default: oneDNN called through
XLA FFI, iga_jax/ops/onednn.py) and in PyTorch 2.13 eager (`aten.convolution_backward`, oneDNN), NCHW and
channels_last, denormals flushed as XLA does. Interleaved: each repetition times every layer and
pass in both frameworks back to back; medians of `--reps`. It also says which XLA:CPU runtime
runs each pass (an Eigen convolution thunk, or a YNNPACK fusion), read from the compiled HLO.

The point (docs/PERFORMANCE.md; docs/history/2026-12-15-jax-vs-pytorch.md): the train step's gap to PyTorch is in the convolutions;
this shows which pass of which layer, and by how much, without the rest of the step around it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's iga_jax, not an installed one

from _timing import machine_line, median_ms  # noqa: E402  (benchmarks/' one timer; this script's folder is on sys.path)

import iga_jax  # noqa: E402,F401  (the project's XLA flags, before jax starts its CPU backend)


def layers(cfg, batch: int) -> list[dict]:
    """The decoder's convolutions as (name, padded input [B, Hp, Wp, C], kernel [k, k, C, O])."""
    m = cfg.model
    h = m.feat_hw
    out = [{"name": "stem 1x1", "x": (batch, h, h, m.feat_dim), "k": 1, "o": m.stem_width}]
    c = m.stem_width
    for i, (o, f) in enumerate(zip(m.widths, m.upsample, strict=True)):
        if f == 2 and m.upsample_impl == "subpixel":
            # upsample2_conv3x3: a 2x2 conv of the once-padded low-res map to 4*O phases.
            out.append({"name": f"block{i} x2 (folded 2x2)", "x": (batch, h + 2, h + 2, c), "k": 2, "o": 4 * o})
            h *= 2
        else:
            h *= f
            out.append({"name": f"block{i} 3x3", "x": (batch, h + 2, h + 2, c), "k": 3, "o": o})
        c = o
    out.append({"name": "head 1x1", "x": (batch, h, h, c), "k": 1, "o": 1})
    return out


def gflop(layer: dict) -> float:
    b, hp, wp, c = layer["x"]
    k, o = layer["k"], layer["o"]
    return 2 * b * (hp - k + 1) * (wp - k + 1) * c * o * k * k / 1e9


def xla_runtime(hlo: str) -> str:
    """What runs a compiled convolution pass: a oneDNN call, a YNNPACK fusion, an Eigen convolution thunk, or a dot."""
    if "onednn" in hlo.lower():
        return "onednn"
    return "ynnpack" if "__ynn_fusion" in hlo else ("eigen" if re.search(r"\bconvolution\(", hlo) else "dot")


def jax_passes(layer: dict, impl: str = "lax"):
    """Three zero-argument callables (fwd, dx, dw) that block until done, and the XLA runtime of each.

    impl "lax" is XLA's own convolution; "onednn" the model's default, oneDNN through XLA FFI
    (iga_jax/ops/onednn.py), whose HLO is a custom call."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from iga_jax.ops.reference import conv2d

    rng = np.random.default_rng(0)
    b, hp, wp, c = layer["x"]
    k, o = layer["k"], layer["o"]
    x = jnp.asarray(rng.standard_normal((b, hp, wp, c), np.float32))
    w = jnp.asarray(rng.standard_normal((k, k, c, o), np.float32) * 0.05)
    dy = jnp.asarray(rng.standard_normal((b, hp - k + 1, wp - k + 1, o), np.float32))
    conv = lambda x, w: conv2d(x, w, 0, impl)  # noqa: E731  (x is already padded)
    fns = {
        "fwd": (jax.jit(conv), (x, w)),
        "dx": (jax.jit(lambda x, w, dy: jax.vjp(lambda x: conv(x, w), x)[1](dy)[0]), (x, w, dy)),
        "dw": (jax.jit(lambda x, w, dy: jax.vjp(lambda w: conv(x, w), w)[1](dy)[0]), (x, w, dy)),
    }
    out = {}
    for name, (f, args) in fns.items():
        out[name] = ((lambda f=f, args=args: jax.block_until_ready(f(*args))), xla_runtime(f.lower(*args).compile().as_text()))
    return out


def torch_passes(layer: dict, channels_last: bool):
    import torch

    b, hp, wp, c = layer["x"]
    k, o = layer["k"], layer["o"]
    g = torch.Generator().manual_seed(0)
    x = torch.randn(b, c, hp, wp, generator=g)
    w = torch.randn(o, c, k, k, generator=g) * 0.05
    dy = torch.randn(b, o, hp - k + 1, wp - k + 1, generator=g)
    if channels_last:
        x, dy = (t.contiguous(memory_format=torch.channels_last) for t in (x, dy))
    conv_bwd = torch.ops.aten.convolution_backward
    args = (dy, x, w, None, (1, 1), (0, 0), (1, 1), False, (0, 0), 1)
    return {
        "fwd": lambda: torch.nn.functional.conv2d(x, w),
        "dx": lambda: conv_bwd(*args, (True, False, False)),
        "dw": lambda: conv_bwd(*args, (False, True, False)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["b16", "b32"], help="registry configs whose convolutions to time (demo: 24x24x432 features)")
    ap.add_argument("--batch", type=int, default=8, help="batch size of every layer")
    ap.add_argument("--reps", type=int, default=3, help="interleaved repetitions (medians reported)")
    ap.add_argument("--steps", type=int, default=7, help="timed calls per pass and repetition (their median is the repetition's)")
    ap.add_argument("--json", action="store_true", help="also print the raw numbers as JSON")
    args = ap.parse_args()

    import torch

    from iga_jax import config as config_lib

    torch.set_flush_denormal(True)  # XLA:CPU flushes denormals; so does the fair twin (docs/history/2026-12-15-jax-vs-pytorch.md)
    demo_widths = {"feat_hw": 24, "feat_dim": 432, "text_dim": 384}  # the demo cache's (EfficientNet-Lite0 at 768 px, MiniLM)
    rows = []
    for name in args.configs:
        cfg = config_lib.get_config(name)
        if cfg.model.unresolved:
            cfg = dataclasses.replace(cfg, model=cfg.model.with_widths(**demo_widths))
        for layer in layers(cfg, args.batch):
            row = {"config": name, **layer, "gflop": gflop(layer), "impls": {}}
            jp = jax_passes(layer)
            row["xla_runtime"] = {p: r for p, (_, r) in jp.items()}
            impls = {"jax": {p: f for p, (f, _) in jp.items()}, "jax onednn": {p: f for p, (f, _) in jax_passes(layer, "onednn").items()},
                     "torch NCHW": torch_passes(layer, False), "torch channels_last": torch_passes(layer, True)}
            row["_fns"] = impls
            rows.append(row)
    for _ in range(args.reps):
        for row in rows:
            for impl, passes in row["_fns"].items():
                for p, fn in passes.items():
                    row["impls"].setdefault(impl, {}).setdefault(p, []).append(median_ms(fn, args.steps))
    print(machine_line())
    print()
    print("| config | layer | padded input | k, out | GFLOP | pass | XLA runtime | JAX lax ms | JAX onednn ms | torch NCHW ms | torch CL ms | JAX lax GFLOP/s | best torch GFLOP/s | lax / best torch speed | onednn / best torch speed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    totals: dict[str, dict[str, float]] = {}
    for row in rows:
        for p in ("fwd", "dx", "dw"):
            ms = {impl: statistics.median(row["impls"][impl][p]) for impl in row["impls"]}
            best = min(ms["torch NCHW"], ms["torch channels_last"])
            t = totals.setdefault(row["config"], {})
            for key, v in (("lax", ms["jax"]), ("onednn", ms["jax onednn"]), ("torch", best)):
                t[key] = t.get(key, 0.0) + v
                t[f"{key} {p}"] = t.get(f"{key} {p}", 0.0) + v
            g = row["gflop"]
            print(f"| {row['config']} | {row['name']} | {'x'.join(map(str, row['x']))} | {row['k']}, {row['o']} | {g:.2f} | {p} | {row['xla_runtime'][p]} | "
                  f"{ms['jax']:.1f} | {ms['jax onednn']:.1f} | {ms['torch NCHW']:.1f} | {ms['torch channels_last']:.1f} | {g / ms['jax'] * 1e3:.0f} | "
                  f"{g / best * 1e3:.0f} | {best / ms['jax']:.2f}x | {best / ms['jax onednn']:.2f}x |")
    print()
    print("| config | JAX | all convs, JAX ms | best torch ms | JAX / torch speed | fwd | dx | dw |")
    print("|---|---|---|---|---|---|---|---|")
    for name, t in totals.items():
        for key in ("lax", "onednn"):
            per = " | ".join(f"{t[f'torch {q}'] / t[f'{key} {q}']:.2f}x" for q in ("fwd", "dx", "dw"))
            print(f"| {name} | {key} | {t[key]:.1f} | {t['torch']:.1f} | {t['torch'] / t[key]:.2f}x | {per} |")
    if args.json:
        print(json.dumps([{k: v for k, v in r.items() if k != "_fns"} for r in rows], indent=1))


if __name__ == "__main__":
    main()
