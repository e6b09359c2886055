"""model.conv_impl=onednn: the XLA FFI oneDNN convolutions (iga_jax/onednn.py, iga_jax/csrc/onednn_conv.cc).

Values and gradients against lax and float64 are in tests/test_model.py (every conv_impl is
checked there); these are the kernel's own contracts: that it is what the default model runs
here, what the compiled step contains, that export and the fallback work, and the build's errors.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from iga_jax import config, model, onednn

X86_LINUX = sys.platform == "linux" and platform.machine() == "x86_64"


def test_the_kernel_loads_on_x86_64_linux_and_is_the_default():
    # pyproject's [train] extra installs oneDNN here and CI has a compiler: if this fails, the
    # default model is silently on the slower lax path, so the install is what is broken.
    if not X86_LINUX:
        pytest.skip("the onednn-cpu-gomp wheel is x86-64 Linux only")
    assert onednn.available() is None, onednn.available()
    assert config.get_config("tiny").model.conv_impl == "onednn"
    assert config.get_config("tiny").model.create(0).conv_impl == "onednn"


@pytest.mark.parametrize("pass_,shape", [("fwd", (8, 96, 96, 64)), ("dx", (8, 96, 96, 64)), ("dw", (8, 96, 96, 64)), ("dw", (8, 48, 48, 128))])
def test_each_pass_runs_an_optimised_oneDNN_kernel_not_the_reference_one(pass_, shape):
    # oneDNN falls back to its scalar "ref:" implementation for layouts it has no kernel for;
    # that would be correct and 10-100x slower. The decoder's shapes must get a jit kernel.
    impl = onednn.implementation(pass_, shape, (3, 3, shape[-1], 32), 1)
    assert impl and not impl.startswith("ref"), impl


def test_the_compiled_train_step_calls_oneDNN_and_has_no_XLA_convolution():
    from iga_jax.train.trainer import loss_fn

    cfg = config.get_config("tiny").model
    net = cfg.create(0)
    batch = {k: jnp.asarray(v) for k, v in cfg.fake_inputs(2, seed=1).items()}
    batch["target"] = jnp.ones((2, cfg.map_hw, cfg.map_hw)) / cfg.map_hw**2
    graphdef, state = nnx.split(net)

    def step(state, batch):
        return jax.value_and_grad(lambda s: loss_fn(nnx.merge(graphdef, s), batch))(state)

    hlo = jax.jit(step).lower(state, batch).compile().as_text()
    assert " convolution(" not in hlo
    for target in onednn.TARGETS:
        assert f'custom_call_target="{target}"' in hlo, target


def test_a_oneDNN_model_exports_to_onnx_through_lax_and_passes_the_parity_gate(tmp_path):
    from iga_jax.export.decoder import export_decoder

    cfg = config.get_config("tiny")
    net = cfg.model.create(0)
    assert net.conv_impl == "onednn"
    parity = export_decoder(net, cfg.model, tmp_path / "decoder.onnx")["parity"]
    assert parity["batch1"] <= parity["tolerance"] and parity["batch4"] <= parity["tolerance"]
    assert net.conv_impl == "onednn"  # the trained model itself is left as it was


def test_without_the_kernel_the_model_warns_once_and_runs_lax(monkeypatch):
    monkeypatch.setattr(onednn, "available", lambda: "no C++ compiler: 'c++' is not on PATH")
    with pytest.warns(RuntimeWarning, match=r"conv_impl=onednn is unavailable here \(no C\+\+ compiler.*using lax"):
        net = config.get_config("tiny").model.create(0)
    assert net.conv_impl == "lax"


def test_bfloat16_models_use_lax_since_the_kernel_is_float32():
    assert model.resolve_conv_impl("onednn", "bfloat16") == "lax"
    with pytest.raises(ValueError, match="float32"):
        onednn.conv(jnp.ones((1, 4, 4, 2), jnp.bfloat16), jnp.ones((3, 3, 2, 2), jnp.bfloat16), 1)


def test_the_kernel_is_a_cached_build_keyed_by_source_and_compiler(tmp_path, monkeypatch):
    # A fresh kernel dir builds once (atomically: no temporary files left), the second call reuses it.
    monkeypatch.setenv("IGA_KERNEL_DIR", str(tmp_path))
    path = onednn.build()
    assert path.parent == tmp_path and path.is_file()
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
    out = subprocess.run([sys.executable, "-m", "iga_jax.onednn", "check"], capture_output=True, text=True, env=env)
    assert out.returncode == 1, out
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0
    assert "no C++ compiler: 'no-such-compiler-iga' is not on PATH" in out.stderr and "falls back to lax" in out.stderr
    build = subprocess.run([sys.executable, "-m", "iga_jax.onednn", "build"], capture_output=True, text=True, env=env)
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
        ref = model.conv2d(x, w, pad, "lax")
        got = jax.jit(lambda x, w, pad=pad: onednn.conv(x, w, pad))(x, w)
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-4 * float(jnp.abs(ref).max()))


def test_the_handlers_refuse_buffers_that_are_not_one_convolution():
    # oneDNN would read and write through descriptors built from x and the kernel alone: a wrong
    # output shape (or a kernel whose input channels are not x's) must fail, not corrupt memory.
    onednn.available()
    x, w = jnp.ones((1, 6, 6, 3)), jnp.ones((3, 3, 3, 2))
    bad_out = jax.ffi.ffi_call("iga_conv_fwd", jax.ShapeDtypeStruct((1, 5, 6, 2), jnp.float32))
    with pytest.raises(Exception, match="do not make one convolution"):
        jax.block_until_ready(bad_out(x, w, pad=np.int64(1)))
    bad_kernel = jax.ffi.ffi_call("iga_conv_fwd", jax.ShapeDtypeStruct((1, 6, 6, 2), jnp.float32))
    with pytest.raises(Exception, match="do not make one convolution"):
        jax.block_until_ready(bad_kernel(x, jnp.ones((3, 3, 4, 2)), pad=np.int64(1)))
    good = jax.ffi.ffi_call("iga_conv_fwd", jax.ShapeDtypeStruct((1, 6, 6, 2), jnp.float32))(x, w, pad=np.int64(1))
    np.testing.assert_allclose(np.asarray(good), np.asarray(model.conv2d(x, w, 1, "lax")), rtol=1e-5)
