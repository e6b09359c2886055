"""iga_jax.ops: one jitted step for every platform, vmap, a 2-device mesh, and conv_impl as a runtime choice.

The kernels' own values and gradients are in tests/test_onednn.py and tests/test_model.py.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from iga_jax import config, ops
from iga_jax.ops import onednn, reference
from iga_jax.train.writers import read_metrics
from tests.conftest import iga


def _train_step_grad(cfg):
    """The trainer's loss gradient for `cfg` (a jitted function) and its arguments."""
    from iga_jax.train.trainer import loss_fn

    graphdef, state = nnx.split(cfg.create(0))
    batch = {k: jnp.asarray(v) for k, v in cfg.fake_inputs(2, seed=1).items()}
    batch["target"] = jnp.ones((2, cfg.map_hw, cfg.map_hw)) / cfg.map_hw**2

    def step(state, batch):
        return jax.value_and_grad(lambda s: loss_fn(nnx.merge(graphdef, s), batch))(state)

    return jax.jit(step), (state, batch)


def _custom_calls(platform: str, cfg) -> set[str]:
    import re

    f, args = _train_step_grad(cfg)
    # The oneDNN targets have no compatibility guarantee, so a CPU export must be told to allow them.
    allow = [jax.export.DisabledSafetyCheck.custom_call(t) for t in onednn.TARGETS]
    text = jax.export.export(f, platforms=[platform], disabled_checks=allow)(*args).mlir_module()
    return set(re.findall(r"stablehlo.custom_call @(\w+)", text))


@pytest.mark.parametrize("fusion", ["mult", "none"])
def test_the_train_step_gradient_exports_for_cuda_and_tpu_without_the_kernel_and_for_cpu_with_it(fusion):
    # The default model (conv_impl onednn): one jitted function, lowered for each platform on this
    # CPU-only machine. A GPU or TPU module must hold no iga_ call (XLA has no implementation for
    # it there); the CPU module must be oneDNN's, forward and both backward passes.
    if onednn.available() is not None:
        pytest.skip(f"the kernel is unavailable here: {onednn.available()}")
    cfg = config.get_config("tiny", [f"model.fusion={fusion}"]).model
    assert cfg.conv_impl == "onednn"
    for platform in ("cuda", "tpu"):
        calls = _custom_calls(platform, cfg)
        assert not {c for c in calls if c.startswith("iga_")}, (platform, calls)
    cpu = _custom_calls("cpu", cfg)
    assert {"iga_conv_fwd", "iga_conv_dx", "iga_conv_dw"} <= cpu, cpu
    assert {"iga_gate_fwd", "iga_gate_bwd"} <= cpu if fusion == "mult" else {"iga_phase_interleave", "iga_phase_deinterleave"} <= cpu


def test_reference_only_traces_no_kernel_and_no_platform_switch():
    cfg = config.get_config("tiny").model
    net = cfg.create(0)
    x = cfg.fake_inputs(2)
    with ops.reference_only():
        jaxpr = str(jax.make_jaxpr(lambda v, t: net(v, t))(x["vision"], x["text"]))
    assert "ffi_call" not in jaxpr and "platform_index" not in jaxpr
    assert "platform_index" in str(jax.make_jaxpr(lambda v, t: net(v, t))(x["vision"], x["text"]))


@pytest.mark.parametrize("interleave", [False, True])
def test_the_ops_vmap_like_the_reference(interleave):
    # vmap_method="sequential": a vmapped layer is a loop of kernel calls, with the reference's values and gradients.
    if onednn.available() is not None:
        pytest.skip(f"the kernel is unavailable here: {onednn.available()}")
    ks = jax.random.split(jax.random.key(0), 5)
    x = jax.random.normal(ks[0], (3, 2, 5, 4, 6))  # vmapped over the leading 3
    kernel, bias = jax.random.normal(ks[1], (3, 3, 6, 8)) * 0.3, jax.random.normal(ks[2], (8,))
    gate = jax.random.normal(ks[3], (3, 2, 8))
    op = ops.upsample2_conv3x3 if interleave else ops.conv

    def loss(impl):
        f = jax.vmap(lambda x, g: op(x, kernel, bias, impl, relu=True, gate=g))
        return lambda x, g: (f(x, g) * jnp.arange(f(x, g).size).reshape(f(x, g).shape) / 100).sum()

    want = jax.value_and_grad(loss("lax"), argnums=(0, 1))(x, gate)
    got = jax.jit(jax.value_and_grad(loss("onednn"), argnums=(0, 1)))(x, gate)
    assert "ffi_call" in str(jax.make_jaxpr(loss("onednn"))(x, gate))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_the_reference_layer_is_the_plain_composition():
    # reference.layer against lax + bias + relu + tiled gate written out, the folded x2 layer included.
    ks = jax.random.split(jax.random.key(1), 4)
    x, k3 = jax.random.normal(ks[0], (2, 4, 5, 3)), jax.random.normal(ks[1], (3, 3, 3, 4))
    b, g = jax.random.normal(ks[2], (4,)), jax.random.normal(ks[3], (2, 4))
    up = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    plain = jax.lax.conv_general_dilated(up, k3, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    want = jax.nn.relu(plain + b) * g[:, None, None, :]
    np.testing.assert_allclose(ops.upsample2_conv3x3(x, k3, b, "lax", relu=True, gate=g), want, rtol=1e-5, atol=1e-5)
    got = reference.layer(x, reference.fold_upsample2_kernel(k3), b, g, pad=1, relu=True, phases=4)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


ARGS = ["--config", "tiny", "train.log_every=1", "train.eval_every=0", "train.progress=false", "--compile-cache="]


def _losses(run):
    return np.array([r["loss"] for r in read_metrics(run / "metrics.jsonl") if "loss" in r])


@pytest.mark.slow
def test_two_cpu_devices_give_the_same_loss_curve_with_onednn_and_lax(tmp_path, tiny_cache):
    # A batch-sharded mesh of 2 CPU devices (a subprocess: the device count is fixed when jax starts):
    # the oneDNN calls run per device (a shard_map), and the run matches the lax one step for step.
    runs = {}
    for impl in ("onednn", "lax"):
        run = tmp_path / impl
        r = iga("train", "--cache", str(tiny_cache), "--workdir", str(run), "--cpu-devices", "2", *ARGS,
                "train.steps=3", f"model.conv_impl={impl}")
        assert r.returncode == 0, r.stderr[-3000:]
        start = json.loads((run / "runtime.json").read_text())["starts"][0]
        assert start["devices"] == 2 and start["conv_impl"]["resolved"] == (impl if onednn.available() is None else "lax")
        runs[impl] = _losses(run)
    assert len(runs["lax"]) == 3 and not np.array_equal(runs["lax"][:1], runs["lax"][-1:])
    np.testing.assert_allclose(runs["onednn"], runs["lax"], rtol=1e-5)


def test_on_a_mesh_the_kernel_runs_per_device_without_gathering_the_batch(tmp_path):
    # The compiled 2-device step: the oneDNN calls on each device's half of the batch (shapes [1, ...]
    # at a global batch of 2), no all-gather of activations, and the gradient all-reduce.
    import subprocess
    import sys

    from tests.conftest import ROOT

    code = """
import jax
jax.config.update("jax_num_cpu_devices", 2)
import jax.numpy as jnp, numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from iga_jax import config
from iga_jax.train.trainer import loss_fn
cfg = config.get_config("tiny").model
graphdef, state = nnx.split(cfg.create(0))
batch = {k: jnp.asarray(v) for k, v in cfg.fake_inputs(2, seed=1).items()}
batch["target"] = jnp.ones((2, cfg.map_hw, cfg.map_hw)) / cfg.map_hw**2
mesh = Mesh(np.array(jax.devices()), ("data",))
batch = jax.device_put(batch, NamedSharding(mesh, P("data")))
step = jax.jit(jax.value_and_grad(lambda s, b: loss_fn(nnx.merge(graphdef, s), b)))
with jax.set_mesh(mesh):
    hlo = step.lower(state, batch).compile().as_text()
    loss = float(step(state, batch)[0])
print(loss)
import re
print(sorted(set(re.findall(r'f32\\[(\\d+),\\d+,\\d+,\\d+\\]\\S* custom-call\\(', hlo))))
print("all-gather" in hlo, "all-reduce" in hlo)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    loss, batches, comms = r.stdout.strip().splitlines()[-3:]
    if onednn.available() is None:
        assert batches == "['1']", batches  # every kernel call sees one device's shard
    assert comms == "False True", comms
    f, args = _train_step_grad(config.get_config("tiny").model)
    np.testing.assert_allclose(float(loss), float(f(*args)[0]), rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("first,then", [("onednn", "lax"), ("lax", "onednn")])
def test_a_run_resumes_with_the_other_conv_impl_from_the_same_checkpoints(tmp_path, tiny_cache, first, then):
    # conv_impl is outside the model's identity: resume accepts a change, restores the same
    # checkpoint, and continues the uninterrupted run's curve to float32 tolerance.
    steps = [*ARGS, "train.steps=4", "train.ckpt_every=2"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert iga("train", "--cache", str(tiny_cache), "--workdir", str(full), *steps, f"model.conv_impl={first}").returncode == 0
    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(cut), *steps, f"model.conv_impl={first}",
            env={"IGA_FAULT_KILL_AFTER_STEP": "2"})
    assert r.returncode != 0
    r = iga("train", "--cache", str(tiny_cache), "--workdir", str(cut), *steps, f"model.conv_impl={then}", "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    starts = json.loads((cut / "runtime.json").read_text())["starts"]
    assert [(s["step"], s["conv_impl"]["configured"]) for s in starts] == [(0, first), (2, then)]
    a, b = _losses(full), _losses(cut)
    assert len(a) == len(b) == 4
    np.testing.assert_array_equal(a[:2], b[:2])
    np.testing.assert_allclose(b[2:], a[2:], rtol=1e-4)
