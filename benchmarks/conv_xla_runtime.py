"""Which XLA:CPU runtime runs a convolution's three passes under each XLA flag set, and how fast.

    .venv/bin/python benchmarks/conv_xla_runtime.py

Runs itself once per flag set in a fresh process (XLA reads XLA_FLAGS once, at start) with
IGA_XLA_DEFAULTS=0, so that only the flags named run: none; `ynn_fusion_type=dot` (the project's
default, iga_jax/__init__.py); `dot,individual_convolution`; `individual_convolution`;
`--xla_cpu_use_xnnpack=false`; the two oneDNN switches. For three decoder layers it prints the
forward, input-gradient and kernel-gradient GFLOP/s and the runtime read from the compiled HLO
(`__ynn_fusion` around the convolution, an Eigen convolution thunk, a oneDNN custom call).
docs/BENCHMARKS.md (issue 17) has the run.
"""

from __future__ import annotations

import os
import subprocess
import sys

FLAG_SETS = [
    "",
    "--xla_cpu_experimental_ynn_fusion_type=dot",
    "--xla_cpu_experimental_ynn_fusion_type=dot,individual_convolution",
    "--xla_cpu_experimental_ynn_fusion_type=individual_convolution",
    "--xla_cpu_use_xnnpack=false",
    "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_custom_call=true --xla_cpu_experimental_ynn_fusion_type=dot",
]
SHAPES = [(8, 98, 64, 3, 64), (8, 98, 64, 3, 32), (8, 50, 128, 3, 128)]  # (B, padded side, C, k, O)


def child() -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from conv_layers import median_ms, xla_runtime  # this script's folder is on sys.path

    def ms(f, *a):
        return median_ms(lambda: jax.block_until_ready(f(*a)), 9)

    def runtime(f, *a):
        return xla_runtime(f.lower(*a).compile().as_text())

    conv = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))  # noqa: E731
    rng = np.random.default_rng(0)
    print(f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    for b, hp, c, k, o in SHAPES:
        h = hp - k + 1
        x = jnp.asarray(rng.standard_normal((b, hp, hp, c), np.float32))
        w = jnp.asarray(rng.standard_normal((k, k, c, o), np.float32))
        dy = jnp.asarray(rng.standard_normal((b, h, h, o), np.float32))
        g = 2 * b * h * h * c * o * k * k / 1e9
        passes = {
            "fwd": (jax.jit(conv), (x, w)),
            "dx": (jax.jit(lambda x, w, dy: jax.vjp(lambda x: conv(x, w), x)[1](dy)[0]), (x, w, dy)),
            "dw": (jax.jit(lambda x, w, dy: jax.vjp(lambda w: conv(x, w), w)[1](dy)[0]), (x, w, dy)),
        }
        cells = [f"{p} {g / ms(f, *a) * 1e3:.0f} GFLOP/s [{runtime(f, *a)}]" for p, (f, a) in passes.items()]
        print(f"  {(b, hp, hp, c, k, o)}: " + ", ".join(cells), flush=True)


def main() -> None:
    if "--child" in sys.argv:
        return child()
    for flags in FLAG_SETS:
        env = {**os.environ, "XLA_FLAGS": flags, "IGA_XLA_DEFAULTS": "0"}
        subprocess.run([sys.executable, __file__, "--child"], env=env, check=True)


if __name__ == "__main__":
    main()
