import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from iga_jax import config, model, ops
from iga_jax.loss import cross_entropy
from iga_jax.ops import reference


@pytest.mark.parametrize("fusion", ["mult", "film", "add", "none"])
def test_output_shape_and_fusion_params(fusion):
    cfg = config.get_config("tiny", [f"model.fusion={fusion}"]).model
    net = cfg.create(0)
    x = cfg.fake_inputs(batch=3)
    logits = net(x["vision"], x["text"])
    assert logits.shape == (3, cfg.map_hw, cfg.map_hw)
    n_fusers = len(net.fusers)
    assert n_fusers == (0 if fusion == "none" else 3)
    # The text changes the output exactly when there is a fusion.
    other = net(x["vision"], x["text"][::-1])
    moved = not np.allclose(np.asarray(logits[0]), np.asarray(other[0]))
    assert moved == (fusion != "none")


def test_spec_matches_fake_inputs():
    cfg = config.get_config("b32").model
    spec = cfg.inputs_spec(batch=2)
    fake = cfg.fake_inputs(batch=2)
    assert {k: (v.shape, v.dtype) for k, v in spec.items()} == {k: (v.shape, v.dtype) for k, v in fake.items()}
    assert spec["vision"].shape == (2, 24, 24, 768)


def test_hadamard_is_elementwise_product_of_tiled_dense():
    f = model.Fusion(4, 3, "mult", rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(1), (2, 5, 5, 3))
    g = jax.random.normal(jax.random.key(2), (2, 4))
    gate = g @ f.gate.kernel[...] + f.gate.bias[...]
    np.testing.assert_allclose(f(x, g), x * gate[:, None, None, :], rtol=1e-6)


def test_upsample_nearest_repeats():
    x = jnp.arange(4.0).reshape(1, 2, 2, 1)
    y = model.upsample_nearest(x, 2)[0, :, :, 0]
    np.testing.assert_array_equal(y, [[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 3, 3], [2, 2, 3, 3]])


def test_map_heads_agree_with_the_robots_and_the_softmax_never_vanishes():
    from iga_jax import bundle

    logits = jnp.array([[[-1.0, 2.0]]])
    np.testing.assert_array_equal(model.affordance(logits, "relu"), [[[0.0, 2.0]]])
    np.testing.assert_array_equal(model.affordance(logits), [[[0.0, 2.0]]])  # a positive peak: the paper's ReLU
    np.testing.assert_allclose(model.affordance(logits, "spatial_softmax"), [[[np.exp(-3.0), 1.0]]], rtol=1e-6)
    # every logit negative: the paper's ReLU head is zero everywhere, the fallback keeps the argmax
    shifted = np.asarray(logits) - 10.0
    assert float(np.max(bundle.affordance_map(shifted, "relu"))) == 0.0
    np.testing.assert_allclose(bundle.affordance_map(shifted, "relu_softmax_fallback"), [[[np.exp(-3.0), 1.0]]], rtol=1e-6)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 5, 7)).astype(np.float32) * 4
    x[1] -= x[1].max() + 1.0  # one map all negative (falls back), one not (ReLU), in one batch
    for act in bundle.MAP_ACTIVATIONS:
        np.testing.assert_allclose(bundle.affordance_map(x, act), model.affordance(jnp.asarray(x), act), rtol=1e-5, atol=1e-7)
    # shift-invariant like the loss it comes from; its argmax is the offline metrics' argmax
    both = bundle.affordance_map(x, "relu_softmax_fallback")
    np.testing.assert_array_equal(both[0], np.maximum(x[0], 0))
    np.testing.assert_allclose(both[1], np.exp(x[1] - x[1].max()), rtol=1e-6)
    np.testing.assert_allclose(bundle.affordance_map(x + 3.0, "spatial_softmax"), bundle.affordance_map(x, "spatial_softmax"), rtol=1e-5)
    assert (bundle.affordance_map(x, "spatial_softmax").reshape(2, -1).argmax(-1) == x.reshape(2, -1).argmax(-1)).all()


def test_cross_entropy_matches_formula():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(2, 4, 4)).astype(np.float32)
    target = rng.random((2, 4, 4)).astype(np.float32)
    pg = target / target.sum(axis=(1, 2), keepdims=True)
    z = logits.reshape(2, -1)
    log_pa = (z - np.log(np.exp(z).sum(-1, keepdims=True))).reshape(2, 4, 4)
    expect = -(pg * log_pa).sum(axis=(1, 2))
    np.testing.assert_allclose(cross_entropy(jnp.asarray(logits), jnp.asarray(target)), expect, rtol=1e-5)
    # Scaling the ground truth does not change the loss (it is normalised to a distribution).
    np.testing.assert_allclose(cross_entropy(jnp.asarray(logits), jnp.asarray(target * 7)), expect, rtol=1e-5)
    # A prediction concentrated on the target's peak has lower loss than the reverse.
    t = np.zeros((1, 4, 4), np.float32)
    t[0, 1, 2] = 1
    good = np.where(t > 0, 5.0, 0.0).astype(np.float32)
    assert float(cross_entropy(good, t)[0]) < float(cross_entropy(-good, t)[0])


def test_subpixel_upsample_conv_equals_repeat_then_conv():
    x = jax.random.normal(jax.random.key(0), (2, 5, 6, 3))
    k = jax.random.normal(jax.random.key(1), (3, 3, 3, 4))
    bias = jnp.arange(4.0)
    ref = jax.lax.conv_general_dilated(model.upsample_nearest(x, 2), k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")) + bias
    np.testing.assert_allclose(ops.upsample2_conv3x3(x, k, bias), ref, atol=1e-5)


def test_upsample_impls_give_the_same_model():
    cfg_a = config.get_config("tiny", ["model.upsample_impl=subpixel"]).model
    cfg_b = config.get_config("tiny", ["model.upsample_impl=repeat"]).model
    a, b = cfg_a.create(0), cfg_b.create(0)
    x = cfg_a.fake_inputs(2)
    np.testing.assert_allclose(a(x["vision"], x["text"]), b(x["vision"], x["text"]), atol=1e-5)
    # and the same gradients, since training runs through the folded kernel
    ga = nnx.grad(lambda m: m(x["vision"], x["text"]).sum())(a)
    gb = nnx.grad(lambda m: m(x["vision"], x["text"]).sum())(b)
    for (ka, va), (kb, vb) in zip(nnx.to_flat_state(ga), nnx.to_flat_state(gb), strict=True):
        assert ka == kb
        np.testing.assert_allclose(va[...], vb[...], rtol=1e-4, atol=1e-5)


def test_bfloat16_compute_keeps_float32_params_and_logits():
    f32 = config.get_config("tiny").model.create(0)
    bf16 = config.get_config("tiny", ["model.dtype=bfloat16"]).model.create(0)
    # Same seed, same float32 params: only the arithmetic differs.
    for (ka, va), (kb, vb) in zip(nnx.to_flat_state(nnx.state(f32, nnx.Param)), nnx.to_flat_state(nnx.state(bf16, nnx.Param)), strict=True):
        assert ka == kb and vb[...].dtype == jnp.float32
        np.testing.assert_array_equal(va[...], vb[...])
    x = config.get_config("tiny").model.fake_inputs(4)
    a, b = f32(x["vision"], x["text"]), bf16(x["vision"], x["text"])
    assert b.dtype == jnp.float32
    # bfloat16 keeps 8 mantissa bits: close to float32, but not equal (else no bf16 ran at all).
    rel = float(jnp.abs(a - b).max() / jnp.abs(a).max())
    assert 1e-5 < rel < 5e-2, rel
    g = nnx.grad(lambda m: m(x["vision"], x["text"]).sum())(bf16)
    assert all(v[...].dtype == jnp.float32 and bool(jnp.isfinite(v[...]).all()) for _, v in nnx.to_flat_state(g))


def test_unknown_dtype_is_a_config_error():
    from iga_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="model.dtype"):
        config.get_config("tiny", ["model.dtype=float16"])


@pytest.mark.parametrize("impl", ["patches", "taps", "onednn"])
@pytest.mark.parametrize("ksize,pad", [(3, 1), (2, 1), (1, 0), (3, 0)])
def test_conv_as_dots_equals_lax_conv_and_its_gradients(impl, ksize, pad):
    from iga_jax.ops import onednn

    def conv(x, k, pad, impl):
        return onednn.conv(x, k, pad) if impl == "onednn" else reference.conv2d(x, k, pad, impl)

    x = jax.random.normal(jax.random.key(0), (2, 6, 5, 3))
    k = jax.random.normal(jax.random.key(1), (ksize, ksize, 3, 4))
    ref = jax.lax.conv_general_dilated(x, k, (1, 1), [(pad, pad)] * 2, dimension_numbers=("NHWC", "HWIO", "NHWC"))
    np.testing.assert_allclose(conv(x, k, pad, impl), ref, rtol=1e-5, atol=1e-5)

    def loss(f):
        return lambda xx, kk: (f(xx, kk) ** 2 * jnp.arange(4.0)).sum()  # a weighting so every output channel counts differently

    gx, gk = jax.grad(loss(lambda xx, kk: conv(xx, kk, pad, impl)), argnums=(0, 1))(x, k)
    rx, rk = jax.grad(loss(lambda xx, kk: reference.conv2d(xx, kk, pad, "lax")), argnums=(0, 1))(x, k)
    np.testing.assert_allclose(gx, rx, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(gk, rk, rtol=1e-4, atol=1e-4)


def test_matmul_custom_backward_is_the_matmul_gradient():
    x = jax.random.normal(jax.random.key(0), (7, 5))
    w = jax.random.normal(jax.random.key(1), (5, 3))
    dy = jax.random.normal(jax.random.key(2), (7, 3))
    _, vjp = jax.vjp(reference.matmul, x, w)
    gx, gw = vjp(dy)
    np.testing.assert_allclose(gx, dy @ w.T, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gw, x.T @ dy, rtol=1e-5, atol=1e-5)


def _loss_grads(impl: str, overrides: list[str], f64: bool, name: str = "tiny"):
    from iga_jax.train.trainer import loss_fn

    cfg = config.get_config(name, [f"model.conv_impl={impl}", *overrides]).model
    net = cfg.create(0)
    rng = np.random.default_rng(0)
    dt = np.float64 if f64 else np.float32
    batch = {"vision": rng.normal(size=(3, cfg.feat_hw, cfg.feat_hw, cfg.feat_dim)).astype(dt),
             "text": rng.normal(size=(3, cfg.text_dim)).astype(dt),
             "target": rng.random((3, cfg.map_hw, cfg.map_hw)).astype(dt)}
    if f64:
        nnx.update(net, jax.tree.map(lambda v: v.astype(jnp.float64), nnx.state(net, nnx.Param)))
    loss, grads = nnx.jit(nnx.value_and_grad(loss_fn))(net, batch)
    return float(loss), {"/".join(map(str, k)): np.asarray(v[...], np.float64) for k, v in nnx.to_flat_state(grads)}


def _assert_close_to_float64(impls, overrides, name="tiny"):
    # Every conv_impl's loss and gradients against the same model, weights and batch computed in
    # float64 (the XLA-flag check's method).
    with jax.enable_x64(True):
        ref_loss, ref = _loss_grads("lax", overrides, f64=True, name=name)
    top = max(float(np.abs(v).max()) for v in ref.values())
    keys = [k for k, v in ref.items() if float(np.abs(v).max()) > 1e-6 * top]  # not the head bias: its exact gradient is 0
    assert len(keys) == len(ref) - 1
    for impl in impls:
        loss, g = _loss_grads(impl, overrides, f64=False, name=name)
        assert abs(loss - ref_loss) <= 1e-5 * abs(ref_loss), (impl, loss, ref_loss)
        worst = max(float(np.abs(g[k] - ref[k]).max() / np.abs(ref[k]).max()) for k in keys)
        assert worst < 1e-4, (impl, worst)


@pytest.mark.parametrize("upsample_impl", ["subpixel", "repeat"])
def test_conv_impls_train_the_same_model_close_to_float64(upsample_impl):
    # The shipped speed-ups must not change the numbers.
    _assert_close_to_float64(("lax", "patches", "taps", "auto", "shift", "onednn"), [f"model.upsample_impl={upsample_impl}"])


@pytest.mark.parametrize("impl", ["shift", "onednn"])
def test_conv_impl_trains_a_b16_shaped_model_close_to_float64(impl):
    # b16's structure (stem, 3x3 at the feature grid, the folded x2 upsample, two 3x3 convs at the
    # map's size, 1x1 head) at small widths: conv_impl=shift's padded grids and flat offsets, and
    # oneDNN's primitives, at every layer kind of the config they were built for.
    small = ["model.feat_hw=6", "model.feat_dim=16", "model.text_dim=8", "model.stem_width=16", "model.widths=16,8,8,4"]
    _assert_close_to_float64((impl,), small, name="b16")


def test_pointwise_dot_trains_the_same_model_close_to_float64_and_its_kernel_gradient_is_a_dot(tmp_path):
    from iga_jax.export.decoder import export_decoder
    from iga_jax.ops.reference import conv2d

    _assert_close_to_float64(("lax",), ["model.pointwise_dot=true"])
    x, w = jnp.ones((2, 12, 12, 48)), jnp.full((1, 1, 48, 16), 0.1)
    r = jax.random.normal(jax.random.key(0), (2, 12, 12, 16))

    def kernel_grad(pointwise_dot):
        f = jax.jit(jax.grad(lambda w, x: (conv2d(x, w, 0, "lax", pointwise_dot) * r).sum()))
        return f(w, x), f.lower(w, x).compile().as_text()

    (g_dot, hlo_dot), (g_conv, hlo_conv) = kernel_grad(True), kernel_grad(False)
    np.testing.assert_allclose(np.asarray(g_dot), np.asarray(g_conv), rtol=1e-5, atol=1e-4)
    assert " convolution(" in hlo_conv and " convolution(" not in hlo_dot
    # A run trained with it exports like any other (the custom VJP's forward is a plain dot).
    cfg = config.get_config("tiny", ["model.pointwise_dot=true"])
    parity = export_decoder(cfg.model.create(), cfg.model, tmp_path / "decoder.onnx")["parity"]
    assert parity["batch1"] <= parity["tolerance"] and parity["batch4"] <= parity["tolerance"]


def test_conv_impl_is_checked():
    from iga_jax.errors import ConfigError

    with pytest.raises(ConfigError, match=r"model.conv_impl: expected lax\|patches\|taps\|auto\|shift\|onednn, found 'im2col'"):
        config.get_config("tiny", ["model.conv_impl=im2col"])


def test_bias_add_gradient_is_the_sum_of_dy_computed_as_a_dot():
    # bias_add's backward must be exactly autodiff's (dy, dy summed over every leading axis),
    # and must be a dot in the compiled step, not XLA's reduce-window tree (the point of it).
    from iga_jax.ops.reference import bias_add

    y = jax.random.normal(jax.random.key(0), (3, 5, 7, 6))
    b = jax.random.normal(jax.random.key(1), (6,))
    dy = jax.random.normal(jax.random.key(2), y.shape)
    _, vjp = jax.vjp(bias_add, y, b)
    dy_got, db_got = vjp(dy)
    np.testing.assert_array_equal(np.asarray(dy_got), np.asarray(dy))
    np.testing.assert_allclose(np.asarray(db_got), np.asarray(dy).sum((0, 1, 2)), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(bias_add(y, b)), np.asarray(y + b))

    # A [2, 96, 96, 64] dy that XLA cannot fold away: the plain add's bias gradient compiles to a
    # reduce-window tree, bias_add's to one dot and no reduce-window.
    y, b0 = jnp.ones((2, 96, 96, 64)), jnp.zeros(64)

    def compiled(add):
        return jax.jit(jax.grad(lambda b, y: (add(y, b) ** 2).sum())).lower(b0, y).compile().as_text()

    ours, plain = compiled(bias_add), compiled(lambda y, b: y + b)
    assert "reduce-window" in plain and " dot(" not in plain
    assert "reduce-window" not in ours and " dot(" in ours


@pytest.mark.parametrize("kind", ["mult", "film", "add"])
def test_fusion_gradients_equal_the_plain_broadcasts_and_compile_to_dots(kind):
    # tile_hw only changes how the broadcast's gradient is computed (a batched dot, not XLA's
    # reduction): every fusion kind's gradients must equal autodiff's of the plain broadcast,
    # and the compiled gradient of the gate must hold no reduce-window tree over the big tensor.
    f = model.Fusion(6, 5, kind, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(0), (3, 9, 7, 5))
    g = jax.random.normal(jax.random.key(1), (3, 6))
    r = jax.random.normal(jax.random.key(2), x.shape)
    params = nnx.state(f, nnx.Param)
    graph = nnx.graphdef(f)

    def plain(p, x, g):
        m = nnx.merge(graph, p)
        lin = {"mult": ("gate",), "film": ("gamma", "beta"), "add": ("shift",)}[kind]
        v = [getattr(m, n)(g)[:, None, None, :] for n in lin]
        return x * v[0] if kind == "mult" else (x * v[0] + v[1] if kind == "film" else x + v[0])

    def loss(fn):
        return jax.jit(jax.grad(lambda p, x: (fn(p, x, g) * r).sum(), argnums=(0, 1)))

    ours = loss(lambda p, x, g: nnx.merge(graph, p)(x, g))
    (gp, gx), (rp, rx) = ours(params, x), loss(plain)(params, x)
    np.testing.assert_allclose(np.asarray(gx), np.asarray(rx), rtol=1e-5, atol=1e-5)
    for a, b in zip(jax.tree.leaves(gp), jax.tree.leaves(rp), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(nnx.merge(graph, params)(x, g)), np.asarray(plain(params, x, g)))
    if kind == "mult":
        big = jnp.ones((2, 96, 96, 5))

        def compiled(fn):
            return jax.jit(jax.grad(lambda p, x: (fn(p, x, g[:2]) ** 2).sum())).lower(params, big).compile().as_text()

        assert "reduce-window" in compiled(plain)
        hlo = compiled(lambda p, x, g: nnx.merge(graph, p)(x, g))
        assert "reduce-window" not in hlo and " dot(" in hlo
