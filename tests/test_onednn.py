"""model.conv_impl=onednn: the XLA FFI oneDNN convolutions (iga_jax/ops/onednn.py, iga_jax/ops/csrc/onednn_conv.cc).

Values and gradients against lax and float64 are in tests/test_model.py (every conv_impl is
checked there); these are the kernel's own contracts: that it is what the default model runs
here, what the compiled step contains, that export and the fallback work, and the build's errors.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from iga_jax import config, ops
from iga_jax.ops import onednn, reference

X86_LINUX = sys.platform == "linux" and platform.machine() == "x86_64"


def test_the_kernel_loads_on_x86_64_linux_and_is_the_default():
    # pyproject's [train] extra installs oneDNN here and CI has a compiler: if this fails, the
    # default model is silently on the slower lax path, so the install is what is broken.
    if not X86_LINUX:
        pytest.skip("the onednn-cpu-gomp wheel is x86-64 Linux only")
    assert onednn.available() is None, onednn.available()
    assert config.get_config("tiny").model.conv_impl == "onednn"
    assert ops.resolve(config.get_config("tiny").model.conv_impl) == "onednn"


@pytest.mark.parametrize("pass_,shape", [("fwd", (8, 96, 96, 64)), ("dx", (8, 96, 96, 64)), ("dw", (8, 96, 96, 64)), ("dw", (8, 48, 48, 128))])
def test_each_pass_runs_an_optimised_oneDNN_kernel_not_the_reference_one(pass_, shape):
    # oneDNN falls back to its scalar "ref:" implementation for layouts it has no kernel for;
    # that would be correct and 10-100x slower. The decoder's shapes must get a jit kernel.
    impl = onednn.implementation(pass_, shape, (3, 3, shape[-1], 32), 1)
    assert impl and not impl.startswith("ref"), impl


def _compiled_step_hlo(overrides=()):
    from iga_jax.train.trainer import loss_fn

    cfg = config.get_config("tiny", list(overrides)).model
    net = cfg.create(0)
    batch = {k: jnp.asarray(v) for k, v in cfg.fake_inputs(2, seed=1).items()}
    batch["target"] = jnp.ones((2, cfg.map_hw, cfg.map_hw)) / cfg.map_hw**2
    graphdef, state = nnx.split(net)

    def step(state, batch):
        return jax.value_and_grad(lambda s: loss_fn(nnx.merge(graphdef, s), batch))(state)

    return jax.jit(step).lower(state, batch).compile().as_text()


def test_the_compiled_train_step_calls_oneDNN_and_has_no_XLA_convolution():
    # tiny gates every block: the x2 block's interleave is inside its gate (iga_gate_*); without
    # the fusion it is the interleave's own pair of calls.
    gated, plain = _compiled_step_hlo(), _compiled_step_hlo(["model.fusion=none"])
    convs = {"iga_conv_fwd", "iga_conv_dx", "iga_conv_dw"}
    uses = {"gated": (gated, convs | {"iga_gate_fwd", "iga_gate_bwd"}),
            "plain": (plain, convs | {"iga_phase_interleave", "iga_phase_deinterleave"})}
    assert set().union(*(want for _, want in uses.values())) == set(onednn.TARGETS)
    for name, (hlo, want) in uses.items():
        assert " convolution(" not in hlo, name
        for target in onednn.TARGETS:
            assert (f'custom_call_target="{target}"' in hlo) == (target in want), (name, target)


def test_a_oneDNN_model_exports_to_onnx_through_lax_and_passes_the_parity_gate(tmp_path):
    from iga_jax.export.decoder import export_decoder

    cfg = config.get_config("tiny")
    net = cfg.model.create(0)
    assert net.conv_impl == "onednn"
    parity = export_decoder(net, cfg.model, tmp_path / "decoder.onnx")["parity"]
    assert parity["batch1"] <= parity["tolerance"] and parity["batch4"] <= parity["tolerance"]
    assert net.conv_impl == "onednn"  # the trained model itself is left as it was


def test_without_the_kernel_the_step_warns_once_and_runs_lax(monkeypatch):
    # The model is built and traced without the kernel: one warning, at trace time, saying why,
    # and a step with no custom call that computes what the oneDNN step does.
    monkeypatch.setattr(ops, "_warned", set())
    want = jax.jit(lambda: _loss_and_grads(config.get_config("tiny").model))()
    monkeypatch.setattr(onednn, "available", lambda: "the kernel is not built (libiga_onednn_conv-0.so)")
    net = config.get_config("tiny").model.create(0)
    assert net.conv_impl == "onednn"  # the runtime choice as asked for; the ops resolve it
    with pytest.warns(RuntimeWarning, match=r"conv_impl=onednn is unavailable here \(the kernel is not built.*using lax") as rec:
        hlo = _compiled_step_hlo()
    assert len([w for w in rec if issubclass(w.category, RuntimeWarning)]) == 1
    assert 'custom_call_target="iga_' not in hlo
    got = jax.jit(lambda: _loss_and_grads(config.get_config("tiny").model))()
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def _loss_and_grads(cfg):
    from iga_jax.train.trainer import loss_fn

    batch = {k: jnp.asarray(v) for k, v in cfg.fake_inputs(2, seed=1).items()}
    batch["target"] = jnp.ones((2, cfg.map_hw, cfg.map_hw)) / cfg.map_hw**2
    return nnx.value_and_grad(loss_fn)(cfg.create(0), batch)


def test_building_or_exporting_a_model_never_compiles_the_kernel(monkeypatch, tmp_path):
    # The C++ is built at install time (python -m iga_jax.ops.onednn build); a model, its step
    # and its export only load it.
    def no_build(*a, **k):
        raise AssertionError("compiled the kernel at run time")

    monkeypatch.setattr(onednn, "build", no_build)
    monkeypatch.setattr(onednn, "compile_library", no_build)
    from iga_jax.export.decoder import export_decoder

    cfg = config.get_config("tiny")
    net = cfg.model.create(0)
    jax.block_until_ready(_loss_and_grads(cfg.model))
    export_decoder(net, cfg.model, tmp_path / "decoder.onnx")


def test_bfloat16_models_use_lax_since_the_kernel_is_float32():
    assert ops.resolve("onednn", "bfloat16") == "lax"
    assert ops.resolve("onednn", "float32", platform="cuda") == "lax"
    with pytest.raises(ValueError, match="float32"):
        onednn.conv(jnp.ones((1, 4, 4, 2), jnp.bfloat16), jnp.ones((3, 3, 2, 2), jnp.bfloat16), 1)


def test_the_kernel_is_a_cached_build_keyed_by_source_and_compiler(tmp_path, monkeypatch):
    # A fresh kernel dir builds once (atomically: no temporary files left), the second call reuses it.
    monkeypatch.setenv("IGA_KERNEL_DIR", str(tmp_path))
    # Five older builds (other sources or jaxlibs) and a file that is not a kernel: a new build
    # keeps itself and the three newest of the old ones, and touches nothing else.
    old = [tmp_path / f"{onednn.STEM}-{i:016x}.so" for i in range(5)]
    for i, p in enumerate(old):
        p.write_bytes(b"old")
        os.utime(p, (1_000_000 + i, 1_000_000 + i))
    (tmp_path / "notes.txt").write_text("mine")
    path = onednn.build()
    assert path.parent == tmp_path and path.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([path.name, "notes.txt", *(p.name for p in old[2:])])
    for p in [*old[2:], tmp_path / "notes.txt"]:
        p.unlink()
    mtime = path.stat().st_mtime_ns
    assert onednn.build() == path and path.stat().st_mtime_ns == mtime
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    # Another compiler is another kernel (another name), never a reuse of this one.
    import shutil

    if not (shutil.which("g++") and shutil.which("gcc")):
        pytest.skip("needs two compilers to compare")
    monkeypatch.setenv("CXX", "g++")
    a = onednn.library_path()
    monkeypatch.setenv("CXX", shutil.which("g++"))
    b = onednn.library_path()
    assert a == b and a.parent == tmp_path  # the same compiler, named two ways
    monkeypatch.setenv("CXX", "gcc")
    assert onednn.library_path() != a


def test_check_says_what_is_missing_in_one_line_and_exits_1(tmp_path):
    env = dict(os.environ, IGA_KERNEL_DIR=str(tmp_path), CXX="no-such-compiler-iga")
    out = subprocess.run([sys.executable, "-m", "iga_jax.ops.onednn", "check"], capture_output=True, text=True, env=env)
    assert out.returncode == 1, out
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0
    assert "no C++ compiler: 'no-such-compiler-iga' is not on PATH" in out.stderr and "falls back to lax" in out.stderr
    build = subprocess.run([sys.executable, "-m", "iga_jax.ops.onednn", "build"], capture_output=True, text=True, env=env)
    assert build.returncode == 2 and build.stderr.startswith("error: no C++ compiler"), build
    assert list(tmp_path.iterdir()) == []


def test_a_failed_compile_leaves_nothing_behind_and_says_so(tmp_path, monkeypatch):
    # A compiler that fails (here: `false`) must not leave a half-written .so that a later run would load.
    monkeypatch.setenv("IGA_KERNEL_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", "false")
    with pytest.raises(onednn.OneDNNUnavailable, match=r"compiling onednn_conv.cc failed \(.*false exit 1\)"):
        onednn.build()
    assert list(tmp_path.iterdir()) == []


def test_same_values_as_lax_on_the_demo_layer_shapes():
    # The wide layers at their real sizes (the small-shape checks are in test_model.py).
    rng = np.random.default_rng(0)
    for (b, h, c, o, k, pad) in [(2, 24, 432, 256, 1, 0), (2, 24, 256, 4 * 128, 2, 1), (2, 96, 64, 32, 3, 1)]:
        x = jnp.asarray(rng.standard_normal((b, h, h, c), np.float32))
        w = jnp.asarray(rng.standard_normal((k, k, c, o), np.float32) * 0.05)
        ref = reference.conv2d(x, w, pad, "lax")
        got = jax.jit(lambda x, w, pad=pad: onednn.conv(x, w, pad))(x, w)
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-4 * float(jnp.abs(ref).max()))


def test_the_handlers_refuse_buffers_that_are_not_one_convolution():
    # oneDNN would read and write through descriptors built from x and the kernel alone: a wrong
    # output shape (or a kernel whose input channels are not x's, or a bias of another length)
    # must fail, not corrupt memory.
    onednn.available()
    x, w, b = jnp.ones((1, 6, 6, 3)), jnp.ones((3, 3, 3, 2)), jnp.full((2,), 0.5)
    attrs = {"pad": np.int64(1), "relu": np.int64(0)}
    bad_out = jax.ffi.ffi_call("iga_conv_fwd", jax.ShapeDtypeStruct((1, 5, 6, 2), jnp.float32))
    with pytest.raises(Exception, match="do not make one convolution"):
        jax.block_until_ready(bad_out(x, w, b, **attrs))
    bad_kernel = jax.ffi.ffi_call("iga_conv_fwd", jax.ShapeDtypeStruct((1, 6, 6, 2), jnp.float32))
    with pytest.raises(Exception, match="do not make one convolution"):
        jax.block_until_ready(bad_kernel(x, jnp.ones((3, 3, 4, 2)), b, **attrs))
    with pytest.raises(Exception, match="bias length"):
        jax.block_until_ready(bad_kernel(x, w, jnp.ones((3,)), **attrs))
    good = jax.ffi.ffi_call("iga_conv_fwd", jax.ShapeDtypeStruct((1, 6, 6, 2), jnp.float32))(x, w, b, **attrs)
    np.testing.assert_allclose(np.asarray(good), np.asarray(reference.conv2d(x, w, 1, "lax")) + 0.5, rtol=1e-5)


@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("k,pad", [(3, 1), (1, 0), (2, 1)])
def test_conv_bias_is_conv_plus_bias_then_relu_with_autodiffs_gradients(relu, k, pad):
    # The bias and the ReLU applied inside oneDNN's convolution, and the bias gradient summed by
    # its kernel-gradient pass: values and all three gradients must be lax's conv + bias (+ relu)
    # under autodiff, the ReLU's mask included (half the pre-activations are negative here).
    rng = np.random.default_rng(k)
    x = jnp.asarray(rng.standard_normal((3, 7, 6, 5), np.float32))
    w = jnp.asarray(rng.standard_normal((k, k, 5, 4), np.float32) * 0.3)
    b = jnp.asarray(rng.standard_normal((4,), np.float32))
    r = jnp.asarray(rng.standard_normal(reference.conv2d(x, w, pad, "lax").shape, np.float32))

    def ref(x, w, b):
        y = reference.conv2d(x, w, pad, "lax") + b
        return jax.nn.relu(y) if relu else y

    def ours(x, w, b):
        return onednn.conv_bias(x, w, b, pad, relu)

    yr, yo = ref(x, w, b), jax.jit(ours)(x, w, b)
    if relu:
        assert 0.2 < float((yr == 0).mean()) < 0.8
    np.testing.assert_allclose(np.asarray(yo), np.asarray(yr), rtol=1e-5, atol=1e-5)
    grads = [jax.jit(jax.grad(lambda *a, f=f: (f(*a) * r).sum(), argnums=(0, 1, 2)))(x, w, b) for f in (ref, ours)]
    for got, want in zip(grads[1], grads[0], strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-4)


def test_both_kernel_gradient_paths_agree(tmp_path):
    # 3x3 and 2x2 kernel gradients are one sgemm per tap over padded rows (DwTaps); IGA_ONEDNN_DW=conv
    # (read once per process) keeps oneDNN's convolution. Same gradients, bias gradient included,
    # at a batch, a non-square map and the folded layer's h+1 output.
    code = """
import sys, numpy as np, jax, jax.numpy as jnp
from iga_jax.ops import onednn
rng = np.random.default_rng(0)
out = {}
for i, (k, pad) in enumerate([(3, 1), (2, 1), (3, 0)]):
    x = jnp.asarray(rng.standard_normal((3, 9, 7, 6), np.float32))
    w = jnp.asarray(rng.standard_normal((k, k, 6, 5), np.float32))
    b = jnp.asarray(rng.standard_normal((5,), np.float32))
    r = jnp.asarray(rng.standard_normal(onednn.conv_bias(x, w, b, pad).shape, np.float32))
    gw, gb = jax.grad(lambda w, b: (onednn.conv_bias(x, w, b, pad) * r).sum(), argnums=(0, 1))(w, b)
    out[f"w{i}"], out[f"b{i}"] = np.asarray(gw), np.asarray(gb)
np.savez(sys.argv[1], **out)
"""
    runs = {}
    for mode in ("taps", "conv"):
        env = {k: v for k, v in os.environ.items() if k != "IGA_ONEDNN_DW"}
        if mode == "conv":
            env["IGA_ONEDNN_DW"] = "conv"
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path / f"{mode}.npz")], capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        runs[mode] = np.load(tmp_path / f"{mode}.npz")
    for key in runs["conv"].files:
        a, b = runs["taps"][key], runs["conv"][key]
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(np.abs(b).max()), err_msg=key)


def test_the_onednn_model_applies_bias_and_relu_in_the_convolution():
    # The point of conv_bias: no ReLU (a max over an activation) after a oneDNN convolution, the
    # folded x2 layers included (their bias is tiled over the 4 phases), and no bias gradient of
    # its own (bias_add's ones-dot, which the lax model has, as the check that this can fail).
    # Read from the CPU lowering: the jaxpr holds both branches of the ops' platform switch.
    import re

    from iga_jax.train.trainer import loss_fn

    def lowered(impl):
        cfg = config.get_config("tiny", ["model.fusion=none", f"model.conv_impl={impl}"]).model
        batch = {k: jnp.asarray(v) for k, v in cfg.fake_inputs(2, seed=1).items()}
        batch["target"] = jnp.ones((2, cfg.map_hw, cfg.map_hw)) / cfg.map_hw**2
        graphdef, state = nnx.split(cfg.create(0))

        def loss(s):
            return loss_fn(nnx.merge(graphdef, s), batch)

        return jax.jit(loss).lower(state).as_text(), jax.jit(jax.grad(loss)).lower(state).as_text(), cfg

    relu = re.compile(r"stablehlo.maximum .*tensor<\d+x\d+x\d+x\d+xf32>")
    bias_dot = re.compile(r"stablehlo.dot_general .*-> tensor<1x\d+xf32>")
    fwd, bwd, cfg = lowered("onednn")
    assert not relu.search(fwd) and not bias_dot.search(bwd)
    # stem, every block and head: one convolution each, and each x2 block's phase interleave
    assert fwd.count("stablehlo.custom_call @iga_") == len(cfg.widths) + 2 + sum(f == 2 for f in cfg.upsample)
    fwd, bwd, _ = lowered("lax")
    assert relu.search(fwd) and bias_dot.search(bwd)


@pytest.mark.parametrize("shape", [(2, 4, 3, 5), (1, 7, 7, 32), (3, 1, 2, 1)])
def test_the_phase_interleave_copies_equal_the_jnp_form_and_its_gradient(shape):
    # The folded x2 layer's interleave as C++ row copies (and its transpose as the gradient) must
    # be exactly model._interleave_phases and autodiff's transpose of it: no arithmetic, so equal.
    b, h, w, o = shape
    y = jax.random.normal(jax.random.key(0), (b, h + 1, w + 1, 4 * o))
    d = jax.random.normal(jax.random.key(1), (b, 2 * h, 2 * w, o))
    ref, ref_vjp = jax.vjp(lambda y: reference.interleave_phases(y, h, w, o), y)
    got, got_vjp = jax.vjp(lambda y: onednn.interleave_phases(y, h, w), y)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    np.testing.assert_array_equal(np.asarray(got_vjp(d)[0]), np.asarray(ref_vjp(d)[0]))


def test_the_phase_interleave_refuses_shapes_that_are_not_one_layer():
    with pytest.raises(ValueError, match=r"expected y \[B, 5, 4, 4\*O\], found \(1, 5, 5, 8\)"):
        onednn.interleave_phases(jnp.ones((1, 5, 5, 8)), 4, 3)
    onednn.available()
    bad = jax.ffi.ffi_call("iga_phase_interleave", jax.ShapeDtypeStruct((1, 8, 6, 3), jnp.float32))
    with pytest.raises(Exception, match="is not"):
        jax.block_until_ready(bad(jnp.ones((1, 5, 4, 8))))


@pytest.mark.parametrize("interleave,shape", [(True, (3, 5, 4, 6, 8)), (True, (2, 1, 2, 3, 1)), (False, (2, 6, 5, 7, 5)), (False, (1, 3, 3, 4, 16))])
def test_the_gated_layer_equals_relu_conv_then_interleave_times_the_tiled_gate(interleave, shape):
    # conv_relu_gate is the Hadamard-gated layer in one forward and one backward C++ pass (with the
    # ReLU's mask and, for x2 layers, the interleave's transpose): its value and all four gradients
    # must be those of conv_bias -> interleave_phases -> x * gate under autodiff, which share none
    # of its gate code. A wrong mask, phase offset or gate sum would differ by O(1).
    n, h, w, c, o = shape
    ks = jax.random.split(jax.random.key(3), 5)
    kernel = jax.random.normal(ks[0], (2, 2, c, 4 * o) if interleave else (3, 3, c, o))
    x, bias = jax.random.normal(ks[1], (n, h, w, c)), jax.random.normal(ks[2], kernel.shape[-1:])
    gate = jax.random.normal(ks[3], (n, o))

    def ref(x, k, b, g):
        z = onednn.conv_bias(x, k, b, 1, True)
        z = reference.interleave_phases(z, h, w, o) if interleave else z
        return z * g[:, None, None, :]

    def ours(x, k, b, g):
        return onednn.conv_relu_gate(x, k, b, g, 1, interleave)

    want, want_vjp = jax.vjp(ref, x, kernel, bias, gate)
    got, got_vjp = jax.vjp(ours, x, kernel, bias, gate)
    assert got.shape == ((n, 2 * h, 2 * w, o) if interleave else (n, h, w, o))
    assert 0.2 < float((want == 0).mean()) < 0.8  # the ReLU's mask matters
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    ct = jax.random.normal(ks[4], want.shape)
    for g_, w_ in zip(got_vjp(ct), want_vjp(ct), strict=True):
        np.testing.assert_allclose(np.asarray(g_), np.asarray(w_), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("interleave", [True, False])
def test_the_gated_layer_masks_a_non_finite_gradient_to_zero_as_xla_relu_does(interleave):
    # Under the ReLU's mask the input gradient is 0 whatever arrives there (inf, NaN), exactly as
    # jax.nn.relu's where(): a multiply by the 0/1 mask would pass NaN*0 = NaN into dx, dw, db.
    n, h, w, c, o = 2, 4, 5, 3, 8
    ks = jax.random.split(jax.random.key(5), 5)
    kernel = jax.random.normal(ks[0], (2, 2, c, 4 * o) if interleave else (3, 3, c, o))
    x, bias = jax.random.normal(ks[1], (n, h, w, c)), jax.random.normal(ks[2], kernel.shape[-1:])
    gate = jax.random.normal(ks[3], (n, o))

    def ref(x, k, b, g):  # lax and jax.nn.relu: none of the oneDNN code
        z = jax.lax.conv_general_dilated(x, k, (1, 1), [(1, 1), (1, 1)], dimension_numbers=("NHWC", "HWIO", "NHWC"))
        z = jax.nn.relu(z + b)
        z = reference.interleave_phases(z, h, w, o) if interleave else z
        return z * g[:, None, None, :]

    want, want_vjp = jax.vjp(ref, x, kernel, bias, gate)
    got, got_vjp = jax.vjp(lambda *a: onednn.conv_relu_gate(*a, 1, interleave), x, kernel, bias, gate)
    masked = np.asarray(want) == 0
    assert 0.2 < masked.mean() < 0.8
    ct = np.array(jax.random.normal(ks[4], want.shape))
    ct[masked] = np.where(np.arange(masked.sum()) % 2, np.nan, np.inf)
    ct = jnp.asarray(ct)
    for name, g_, w_ in zip(("dx", "dkernel", "dbias"), got_vjp(ct)[:3], want_vjp(ct)[:3], strict=True):
        assert np.isfinite(np.asarray(w_)).all(), name
        np.testing.assert_allclose(np.asarray(g_), np.asarray(w_), rtol=1e-5, atol=1e-5, err_msg=name)


def test_the_gated_layer_refuses_a_gate_that_is_not_one_per_sample_and_channel():
    x, k, b = jnp.ones((2, 4, 4, 3)), jnp.ones((3, 3, 3, 5)), jnp.ones((5,))
    with pytest.raises(ValueError, match=r"expected a float32 gate \[2, 5\], found float32 \(2, 4\)"):
        onednn.conv_relu_gate(x, k, b, jnp.ones((2, 4)), 1)
    with pytest.raises(ValueError, match=r"expected 4\*O kernel outputs"):
        onednn.conv_relu_gate(x, jnp.ones((2, 2, 3, 6)), jnp.ones((6,)), jnp.ones((2, 1)), 1, interleave=True)
    onednn.available()
    bad = jax.ffi.ffi_call("iga_gate_fwd", jax.ShapeDtypeStruct((2, 4, 4, 5), jnp.float32))
    with pytest.raises(Exception, match="the gate is not"):
        jax.block_until_ready(bad(jnp.ones((2, 4, 4, 5)), jnp.ones((2, 4)), phases=np.int64(1)))
    bad = jax.ffi.ffi_call("iga_gate_fwd", jax.ShapeDtypeStruct((2, 8, 6, 2), jnp.float32))
    with pytest.raises(Exception, match="phases must be"):
        jax.block_until_ready(bad(jnp.ones((2, 5, 4, 8)), jnp.ones((2, 2)), phases=np.int64(2)))


def test_the_kernel_is_built_by_the_install_step_and_only_loaded_at_run_time(tmp_path):
    # An empty kernel dir: the ops report "not built" (and compile nothing), the install step's
    # entry point (`make venv` runs it) builds it, then it loads.
    if not X86_LINUX:
        pytest.skip("the onednn-cpu-gomp wheel is x86-64 Linux only")
    env = dict(os.environ, IGA_KERNEL_DIR=str(tmp_path))
    probe = "from iga_jax.ops import onednn; print(onednn.available())"
    before = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    assert "is not built" in before.stdout and "python -m iga_jax.ops.onednn build" in before.stdout, before
    assert list(tmp_path.iterdir()) == []
    build = subprocess.run([sys.executable, "-m", "iga_jax.ops.onednn", "build"], capture_output=True, text=True, env=env)
    assert build.returncode == 0, build.stderr
    assert [p.name for p in tmp_path.iterdir()] == [Path(build.stdout.strip()).name]
    after = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env)
    assert after.stdout.strip() == "None", after
