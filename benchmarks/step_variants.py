"""The demo's train step with and without its four epilogue changes, and the PyTorch twin, interleaved.

    .venv/bin/python benchmarks/step_variants.py [--rounds 40] [--batch 16]

The lever after the oneDNN convolutions (2026-12-22, docs/history/): the memory-bound passes around them. Four changes
are shipped, and each can be undone here in the same process, so all variants are timed side by
side, one step of each in turn (round robin), `--rounds` times:

  shipped        the model as it is: the Hadamard-gated layers as one C++ pass each way after
                 their oneDNN convolution, with the ReLU's mask and the x2 interleave
                 (onednn.conv_relu_gate), bias + ReLU inside the oneDNN convolution
                 (onednn.conv_bias), the ungated x2 layers' interleave as C++ row copies
                 (onednn.interleave_phases)
  unfused_gate   the gate undone: conv_bias, the C++ interleave, then the gate as XLA multiplies
                 with the tile's gradient as a batched dot (model.tile_hw): the step before conv_relu_gate
  xla_interleave that, and the interleave undone: XLA's concatenate of slices (model._interleave_phases)
  no_fused_bias  that, and conv_bias undone: oneDNN's convolution, then bias_add and ReLU as XLA passes
  neither        that, and the tile's gradient as autodiff's reduction (the code before all four)
  torch          the PyTorch twin's eager step (benchmarks/torch_reference.py), 2 threads

Each variant is its own jitted step (value_and_grad + the trainer's optax chain) over the same
weights and one fixed batch of the demo's shapes (24x24x432 features, 384-d text, 96x96 maps;
random values: the speed does not depend on them, docs/BENCHMARKS.md). Prints each variant's
median step and the median of its per-round ratios to `shipped` (> 1: slower than shipped).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # this checkout's iga_jax, not an installed one
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))  # torch_reference lives beside this script

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import nnx  # noqa: E402

from iga_jax import config as config_lib  # noqa: E402
from iga_jax.ops import onednn  # noqa: E402
from iga_jax.ops import reference as model_lib  # noqa: E402
from iga_jax.train.trainer import loss_fn, make_optimizer  # noqa: E402


def _unfused_conv_bias(x, kernel, bias, pad, relu=False):
    y = model_lib.bias_add(onednn.conv(x, kernel, pad), bias)
    return jax.nn.relu(y) if relu else y


def _xla_interleave(y, h, w):
    return model_lib.interleave_phases(y, h, w, y.shape[-1] // 4)


def _unfused_gate(x, kernel, bias, gate, pad, interleave=False):
    y = onednn.conv_bias(x, kernel, bias, pad, True)
    if interleave:
        y = onednn.interleave_phases(y, x.shape[1], x.shape[2])  # patched too in the later variants
    return y * model_lib.tile_hw(gate, y.shape[1], y.shape[2])


def _plain_tile(v, h, w):
    return v[:, None, None, :]  # broadcast by the multiply: autodiff's reduction as the gradient


def make_step(cfg, patches: dict, batch: dict):
    """A jitted train step on `batch`, traced with `patches` (module attribute -> replacement) in place."""
    tx = make_optimizer(cfg.train)[0]
    net = cfg.model.create(0)
    graphdef, params = nnx.split(net, nnx.Param)[0], nnx.state(net, nnx.Param)
    rest = nnx.state(net, nnx.Not(nnx.Param))

    def loss(p, batch):
        return loss_fn(nnx.merge(graphdef, p, rest), batch)

    @jax.jit
    def step(p, opt, batch):
        value, grads = jax.value_and_grad(loss)(p, batch)
        updates, opt = tx.update(grads, opt, p)
        return optax.apply_updates(p, updates), opt, value

    saved = {}
    for (mod, name), fn in patches.items():
        saved[(mod, name)] = getattr(mod, name)
        setattr(mod, name, fn)
    try:
        state = [params, tx.init(params)]

        def run():
            state[0], state[1], value = step(state[0], state[1], batch)
            return float(value)

        run()  # traced now, with the patches in place
    finally:
        for (mod, name), fn in saved.items():
            setattr(mod, name, fn)
    return run


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=40, help="round-robin rounds (one step of each variant per round)")
    p.add_argument("--batch", type=int, default=16, help="batch size (the demo's: 16)")
    p.add_argument("--torch-threads", type=int, default=os.cpu_count() or 1, help="torch.set_num_threads for the twin")
    args = p.parse_args()
    if onednn.available() is not None:
        sys.exit(f"error: this compares oneDNN variants, and the kernel is unavailable here: {onednn.available()}")
    cfg = config_lib.get_config("demo", ["model.feat_hw=24", "model.feat_dim=432", "model.text_dim=384"])
    rng = np.random.default_rng(0)
    m, b = cfg.model, args.batch
    batch = {"vision": rng.normal(size=(b, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32),
             "text": rng.normal(size=(b, m.text_dim)).astype(np.float32),
             "target": rng.random((b, m.map_hw, m.map_hw)).astype(np.float32)}
    on_device = {k: jnp.asarray(v) for k, v in batch.items()}
    gate = {(onednn, "conv_relu_gate"): _unfused_gate}
    xla = {**gate, (onednn, "interleave_phases"): _xla_interleave}
    fused = {**xla, (onednn, "conv_bias"): _unfused_conv_bias}
    steps = {
        "shipped": make_step(cfg, {}, on_device),
        "unfused_gate": make_step(cfg, gate, on_device),
        "xla_interleave": make_step(cfg, xla, on_device),
        "no_fused_bias": make_step(cfg, fused, on_device),
        "neither": make_step(cfg, {**fused, (model_lib, "tile_hw"): _plain_tile}, on_device),
    }
    import torch
    import torch_reference as tr

    torch.set_flush_denormal(True)  # as XLA:CPU computes (time_to_quality.py's default)
    torch.set_num_threads(args.torch_threads)
    net = tr.from_jax(m, m.create(0))
    _, tstep = tr.make_train_step(net, cfg.train)
    tb = {k: torch.from_numpy(v) for k, v in batch.items()}
    steps["torch"] = lambda: tstep(tb["vision"], tb["text"], tb["target"], 100)
    steps["torch"]()
    times = {k: [] for k in steps}
    load0 = open("/proc/loadavg").read().split()[0]
    for _ in range(args.rounds):
        for name, fn in steps.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    load1 = open("/proc/loadavg").read().split()[0]
    print(f"demo step, batch {b}, {args.rounds} rounds, load {load0} -> {load1}, jax {jax.__version__}")
    print("| variant | median step (ms) | p25 / p75 (ms) | per-round ratio to shipped (median) |")
    print("|---|---|---|---|")
    for name, ts in times.items():
        ratio = statistics.median(a / s for a, s in zip(ts, times["shipped"], strict=True))
        print(f"| {name} | {statistics.median(ts) * 1e3:.1f} | {np.percentile(ts, 25) * 1e3:.1f} / {np.percentile(ts, 75) * 1e3:.1f} | {ratio:.3f} |")


if __name__ == "__main__":
    main()
