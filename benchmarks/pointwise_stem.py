"""The decoder's 1x1 stem, forward + both gradients, as XLA's 1x1 convolution or as a dot (model.pointwise_dot).

    .venv/bin/python benchmarks/pointwise_stem.py [--reps 3]

Both forms of `iga_jax.model.conv2d(x, w, 0, "lax", pointwise_dot)` jitted in one process, timed
interleaved (median of 9 calls per repetition, median of `--reps`), at the stems of b16 and b32
(batch 8 and 32) and the demo's (batch 16). docs/BENCHMARKS.md (issue 17) has the run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's iga_jax, not an installed one

import iga_jax  # noqa: E402,F401  (the project's XLA flags)

SHAPES = [(8, 48, 768, 128), (32, 48, 768, 128), (8, 24, 768, 256), (32, 24, 768, 256), (16, 24, 432, 128)]  # (B, side, C, O)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3, help="interleaved repetitions")
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp
    import numpy as np
    from conv_layers import median_ms  # this script's folder is on sys.path

    from iga_jax.ops.reference import conv2d

    def ms(f, *a):
        return median_ms(lambda: jax.block_until_ready(f(*a)), 9)

    rng = np.random.default_rng(0)
    print("| stem (B, side, C, O) | as a dot, ms | as a 1x1 convolution, ms | dot speed |")
    print("|---|---|---|---|")
    for b, s, c, o in SHAPES:
        x = jnp.asarray(rng.standard_normal((b, s, s, c), np.float32))
        w = jnp.asarray(rng.standard_normal((1, 1, c, o), np.float32) * 0.05)
        r = jnp.asarray(rng.standard_normal((b, s, s, o), np.float32))
        fns = {pd: jax.jit(jax.grad(lambda x, w, pd=pd, r=r: jnp.sum(conv2d(x, w, 0, "lax", pd) * r), argnums=(0, 1))) for pd in (True, False)}
        t = {True: [], False: []}
        for _ in range(args.reps):
            for pd, f in fns.items():
                t[pd].append(ms(f, x, w))
        a, bb = statistics.median(t[True]), statistics.median(t[False])
        print(f"| {(b, s, c, o)} | {a:.1f} | {bb:.1f} | {bb / a:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
