"""model.conv_impl=shift: convolutions as flat-offset dots (iga_jax.ops.reference.shift_matmul, conv2d_shift)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iga_jax import ops
from iga_jax.ops import reference


def _weighted(f):
    # A weighting so that every output channel counts differently in the gradient.
    def loss(x, k):
        y = f(x, k)
        return (y**2 * jnp.linspace(0.5, 2.0, y.shape[-1])).sum()

    return loss


def _grads(f, x, k):
    return jax.jit(jax.grad(_weighted(f), argnums=(0, 1)))(x, k)  # one compile, not one per op


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("hw", [(5, 7), (6, 4)])
@pytest.mark.parametrize("ksize,pad", [(1, 0), (1, 1), (2, 0), (2, 1), (3, 0), (3, 1)])
def test_shift_conv_equals_lax_conv_and_its_gradients(batch, hw, ksize, pad):
    x = jax.random.normal(jax.random.key(0), (batch, *hw, 3))
    k = jax.random.normal(jax.random.key(1), (ksize, ksize, 3, 4))
    ref = reference.conv2d(x, k, pad, "lax")
    out = reference.conv2d(x, k, pad, "shift")
    assert out.shape == ref.shape == (batch, hw[0] + 2 * pad - ksize + 1, hw[1] + 2 * pad - ksize + 1, 4)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    gx, gk = _grads(lambda xx, kk: reference.conv2d(xx, kk, pad, "shift"), x, k)
    rx, rk = _grads(lambda xx, kk: reference.conv2d(xx, kk, pad, "lax"), x, k)
    np.testing.assert_allclose(gx, rx, rtol=1e-5, atol=1e-5 * float(jnp.abs(rx).max()))
    np.testing.assert_allclose(gk, rk, rtol=1e-5, atol=1e-5 * float(jnp.abs(rk).max()))


def test_shift_matmul_is_its_definition_and_its_custom_backward_is_the_gradient():
    rng = np.random.default_rng(0)
    n, c, o, offsets = 11, 3, 2, (0, 1, 4, 6)
    x = rng.normal(size=(n, c)).astype(np.float32)
    taps = rng.normal(size=(len(offsets), c, o)).astype(np.float32)
    top = max(offsets)
    # y[top + q] = sum_t x[q + d_t] @ taps[t], rows of x past n read as zero; y[s < top] likewise.
    xz = np.concatenate([np.zeros((top, c), np.float32), x, np.zeros((top, c), np.float32)])
    want = np.stack([sum(xz[s + d] @ taps[t] for t, d in enumerate(offsets)) for s in range(n + top)])
    np.testing.assert_allclose(reference.shift_matmul(jnp.asarray(x), jnp.asarray(taps), offsets), want, rtol=1e-5, atol=1e-5)

    def plain(xx, tt):  # the same sum, differentiated by JAX itself
        return sum(jnp.pad(xx @ tt[t], ((top - d, d), (0, 0))) for t, d in enumerate(offsets))

    dy = jnp.asarray(rng.normal(size=(n + top, o)).astype(np.float32))
    got = jax.vjp(lambda xx, tt: reference.shift_matmul(xx, tt, offsets), x, taps)[1](dy)
    ref = jax.vjp(plain, x, taps)[1](dy)
    for g, r in zip(got, ref, strict=True):
        assert g.shape == r.shape
        np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5)


def test_shift_conv_keeps_the_compute_dtype():
    x = jax.random.normal(jax.random.key(0), (2, 6, 5, 8)).astype(jnp.bfloat16)
    k = jax.random.normal(jax.random.key(1), (3, 3, 8, 4))
    out = jax.jit(lambda xx, kk: reference.conv2d(xx, kk, 1, "shift"))(x, k)
    assert out.dtype == jnp.bfloat16
    ref = reference.conv2d(x.astype(jnp.float32), k, 1, "lax")
    # bfloat16 inputs and kernel (8 mantissa bits), float32 accumulation: close, not equal.
    rel = float(jnp.abs(out.astype(jnp.float32) - ref).max() / jnp.abs(ref).max())
    assert 1e-5 < rel < 2e-2, rel
    gx, gk = jax.jit(jax.grad(lambda xx, kk: reference.conv2d(xx, kk, 1, "shift").astype(jnp.float32).sum(), argnums=(0, 1)))(x, k)
    assert gx.dtype == jnp.bfloat16 and gk.dtype == jnp.float32


@pytest.mark.parametrize("hw", [(4, 4), (3, 5)])
def test_upsample2_conv3x3_with_shift_equals_lax(hw):
    x = jax.random.normal(jax.random.key(0), (2, *hw, 3))
    k = jax.random.normal(jax.random.key(1), (3, 3, 3, 5))
    b = jax.random.normal(jax.random.key(2), (5,))
    ref = ops.upsample2_conv3x3(x, k, b, "lax")
    np.testing.assert_allclose(ops.upsample2_conv3x3(x, k, b, "shift"), ref, rtol=1e-5, atol=1e-5)

    gx, gk = _grads(lambda xx, kk: ops.upsample2_conv3x3(xx, kk, b, "shift"), x, k)
    rx, rk = _grads(lambda xx, kk: ops.upsample2_conv3x3(xx, kk, b, "lax"), x, k)
    np.testing.assert_allclose(gx, rx, rtol=1e-5, atol=1e-5 * float(jnp.abs(rx).max()))
    np.testing.assert_allclose(gk, rk, rtol=1e-5, atol=1e-5 * float(jnp.abs(rk).max()))


@pytest.mark.parametrize("n", [1010, 2048])
def test_shift_matmul_at_row_counts_where_output_padding_broke_ynnpack(n):
    # Two YNNPACK-fused dots whose outputs are padded on opposite sides and added crashed (or read
    # out of bounds) in jaxlib 0.10.2 at these row counts with 32 channels; the shipped form pads
    # the inputs. Jitted, forward and backward, so that the YNNPACK fusions are the ones that run.
    rng = np.random.default_rng(0)
    offsets = tuple(i * 18 + j for i in range(3) for j in range(3))  # a 3x3 conv on a 16-wide map, padded to 18
    top = offsets[-1]
    x = rng.normal(size=(n, 32)).astype(np.float32)
    taps = rng.normal(size=(9, 32, 32)).astype(np.float32)
    dy = rng.normal(size=(n + top, 32)).astype(np.float32)
    y, vjp = jax.vjp(jax.jit(lambda xx, tt: reference.shift_matmul(xx, tt, offsets)), x, taps)
    gx, gt = jax.jit(vjp)(dy)
    xz = np.pad(x, ((top, top), (0, 0)))
    want = sum(xz[d : d + n + top] @ taps[t] for t, d in enumerate(offsets))
    np.testing.assert_allclose(y, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())
    dz = np.pad(dy, ((0, top), (0, 0)))
    want_gx = sum(dz[top - d : top - d + n] @ taps[t].T for t, d in enumerate(offsets))
    want_gt = np.stack([xz[d : d + n + top].T @ dy for d in offsets])
    np.testing.assert_allclose(gx, want_gx, rtol=1e-4, atol=1e-4 * np.abs(want_gx).max())
    np.testing.assert_allclose(gt, want_gt, rtol=1e-4, atol=1e-4 * np.abs(want_gt).max())
