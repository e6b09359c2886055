"""The reference implementation of the decoder's ops, in jax.lax / jnp: it compiles on every platform.

iga_jax.ops dispatches each layer here, or to the oneDNN kernels on CPU (iga_jax/ops/onednn.py,
the same functions). `conv2d`'s `impl` picks among forms of the same convolution: "lax" (XLA's
convolution), "patches" (the kh*kw shifted views concatenated along channels, then one dot with
the [kh*kw*C, O] kernel), "taps" (one [C, O] dot per tap, summed), "auto" (patches for the wide
layers, lax for the narrow ones) or "shift" (taps over the padded map flattened to rows, where a
tap is a row offset: no im2col and no strided copies; conv2d_shift). The dot forms put the
convolutions and their backward passes (dots as well) on the matmul path that the YNNPACK dot
fusion (iga_jax/__init__.py) accelerates (docs/BENCHMARKS.md has the numbers).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from iga_jax.config import CONV_IMPLS

DOT_IMPLS = tuple(i for i in CONV_IMPLS if i != "onednn")  # the forms of conv2d below (all jnp: every platform)

@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def tile_hw(v: jax.Array, h: int, w: int) -> jax.Array:
    """v [B, C] broadcast over space to [B, h, w, C], with the gradient (dy summed over h and w) as one batched dot.

    Autodiff's transpose of the broadcast is a reduce_sum of dy [B, h, w, C] over h and w, a column
    reduction that XLA:CPU runs as reduce-window trees; and because the gate's Dense bias sums that
    result once more over B, XLA fused the product dy * x into two reductions that each read both
    big tensors. ones [B, 1, h*w] @ dy [B, h*w, C] is the same sum as one batched dot, and the bias
    then sums only the small [B, C]: on the demo's three gated layers at batch 16, 6.6 ms against
    31 ms, alone, and the train step 0.87-0.90x (docs/history/).
    """
    return jnp.broadcast_to(v[:, None, None, :], (v.shape[0], h, w, v.shape[1]))


def _tile_hw_fwd(v, h, w):
    return tile_hw(v, h, w), None


def _tile_hw_bwd(h, w, _, dy):
    b, c = dy.shape[0], dy.shape[-1]
    ones = jnp.ones((b, 1, h * w), dy.dtype)
    dv = jax.lax.dot_general(ones, dy.reshape(b, h * w, c), (((2,), (1,)), ((0,), (0,))), preferred_element_type=jnp.float32)
    return (dv[:, 0].astype(dy.dtype),)


tile_hw.defvjp(_tile_hw_fwd, _tile_hw_bwd)


# Row (and column) tap weights of "nearest x2 upsample, then 3x3 conv" seen from the low-resolution
# grid: output row 2i+a reads input rows i-1+a and i+a with these combinations of the kernel rows.
# numpy, not jnp: a jnp constant at import would start the XLA backend before jax.distributed.initialize.
_PHASE_TAPS = np.array([[[1, 0, 0], [0, 1, 1]], [[1, 1, 0], [0, 0, 1]]], np.float32)  # [phase a, tap t, kernel row]


AUTO_MIN_OUTPUTS = 64  # conv_impl "auto": patches for convs with at least this many output channels, lax below


@jax.custom_vjp
def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """x [M, K] @ w [K, N], with a backward pass whose dots are all row-major (see _matmul_bwd)."""
    return jnp.dot(x, w)


def _matmul_fwd(x, w):
    return jnp.dot(x, w), (x, w)


def _matmul_bwd(res, dy):
    x, w = res
    # dW = x^T dy contracts the rows of both, a dot with a column-major left operand, which
    # XLA:CPU's YNNPACK fusion rejects (ynn_support.cc), so it would run on XLA's slower own dot.
    # dW^T = dy^T x has a row-major left operand once dy^T is materialised (dy is the small
    # side: N <= kh*kw*C). The barriers keep XLA from folding the transposes back into the dot
    # (it would swap the operands into x^T dy again); the final transpose is only [N, K].
    dyt = jax.lax.optimization_barrier(dy.T)
    return jnp.dot(dy, w.T), jax.lax.optimization_barrier(jnp.dot(dyt, x)).T


matmul.defvjp(_matmul_fwd, _matmul_bwd)


@jax.custom_vjp
def pointwise(x: jax.Array, w: jax.Array) -> jax.Array:
    """A 1x1 convolution as a dot: x [..., C] @ w [C, O], with matmul's row-major backward.

    XLA:CPU already turns a 1x1 lax convolution's forward and input gradient into dots, but
    not its kernel gradient, which stays an Eigen convolution at 68-143 GFLOP/s: 53 ms for the
    b16 stem's at batch 8, against 14 ms in PyTorch (benchmarks/conv_layers.py). As
    dy^T x (matmul's backward) it is one YNNPACK dot: the stem 0.98-1.32x faster, the whole step
    within noise, so it is an option (model.pointwise_dot), not the default (docs/BENCHMARKS.md).
    """
    return jnp.dot(x, w)


def _pointwise_fwd(x, w):
    return jnp.dot(x, w), (x, w)


def _pointwise_bwd(res, dy):
    x, w = res
    dx, dw = _matmul_bwd((x.reshape(-1, x.shape[-1]), w), dy.reshape(-1, dy.shape[-1]))
    return dx.reshape(x.shape), dw


pointwise.defvjp(_pointwise_fwd, _pointwise_bwd)


@jax.custom_vjp
def bias_add(y: jax.Array, b: jax.Array) -> jax.Array:
    """y [..., O] + b [O], with the bias gradient (dy summed over every leading axis) as one dot.

    Autodiff's reduce_sum of dy [B, H, W, O] over B, H and W is a column reduction, which XLA:CPU
    splits into reduce-window trees that read dy at about 1 GB/s: three of them took 17 ms each in
    the b16 step (docs/PERFORMANCE.md). ones [1, B*H*W] @ dy [B*H*W, O] is the same sum
    as one XLA dot: 1.6 ms against 10.8 ms for the reduction on an [8, 96, 96, 64] dy, alone.
    """
    return y + b


def _bias_add_fwd(y, b):
    return y + b, None


def _bias_add_bwd(_, dy):
    flat = dy.reshape(-1, dy.shape[-1])
    db = jnp.dot(jnp.ones((1, flat.shape[0]), flat.dtype), flat, preferred_element_type=jnp.float32)[0]
    return dy, db.astype(dy.dtype)


bias_add.defvjp(_bias_add_fwd, _bias_add_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def shift_matmul(x: jax.Array, taps: jax.Array, offsets: tuple[int, ...]) -> jax.Array:
    """y[s] = sum_t x[s - top + d_t] @ taps[t]: x [N, C], taps [T, C, O], d_t = offsets[t], top = max -> y [N + top, O].

    Rows of x outside [0, N) read as zero, so row top + q of y is sum_t x[q + d_t] @ taps[t]:
    conv_impl "shift"'s kernel (conv2d_shift). Each tap is written as a dot of x zero-padded by
    (top - d_t, d_t) rows, never as a slice x[d_t : d_t + n]: XLA:CPU's YNNPACK fusion takes dots,
    pads and adds (ynn_matcher.h) but not slices, so each slice was copied out of the fusion (9
    copies of the layer input per 3x3 conv, each way), while this form is one YNNPACK fusion that
    reads x itself. (Padding each tap's dot *output* instead is the same sum, but jaxlib 0.10.2's
    YNNPACK segfaults in its dot kernel on two dots with opposite output pads added, at some row
    counts such as 1010 or 2048: tests/test_conv_shift.py runs those.) The backward pass
    (_shift_matmul_bwd) has the same form.
    """
    return _shift_sum(x, taps, offsets)


def _shift_sum(x, taps, offsets):
    # The taps accumulate in float32 whatever the compute dtype (as a convolution does).
    top = max(offsets)
    dots = (
        jnp.dot(jnp.pad(x, ((top - d, d), (0, 0))), taps[t], preferred_element_type=jnp.float32)
        for t, d in enumerate(offsets)
    )
    return sum(dots).astype(x.dtype)


def _shift_matmul_fwd(x, taps, offsets):
    return _shift_sum(x, taps, offsets), (x, taps)


def _shift_matmul_bwd(offsets, res, dy):
    x, taps = res
    n, top = x.shape[0], max(offsets)
    # dx[r] = sum_t dy[r + top - d_t] @ taps[t]^T, the same shifted sum at the mirrored offsets
    # top - d_t: _shift_sum(dy, taps^T, those) puts it at rows top .. top + n of its result.
    dx = _shift_sum(dy, jnp.swapaxes(taps, 1, 2), tuple(top - d for d in offsets))[top : top + n]
    # dtaps[t] = sum_s x[s - top + d_t]^T dy[s] = pad(x, (top - d_t, d_t))^T dy, computed as
    # (dy^T pad(x, ...))^T so that every dot has a row-major left operand, as YNNPACK wants (see
    # _matmul_bwd); dy^T [O, N + top] is materialised once for all taps, the pad stays inside
    # each YNNPACK fusion, and only the small [O, C] results are transposed back.
    # The barrier on x keeps XLA from sharing these pads with the forward pass's identical ones
    # (CSE), which would materialise all T padded copies of x between the passes.
    dyt, x = jax.lax.optimization_barrier((dy.T, x))
    dtaps = jnp.stack(
        [jnp.dot(dyt, jnp.pad(x, ((top - d, d), (0, 0))), preferred_element_type=jnp.float32) for d in offsets]
    )
    return dx, jnp.swapaxes(jax.lax.optimization_barrier(dtaps), 1, 2).astype(taps.dtype)


shift_matmul.defvjp(_shift_matmul_fwd, _shift_matmul_bwd)


def conv2d_shift(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """VALID stride-1 conv of the (already padded) x [B,Hp,Wp,C] with kernel [kh,kw,C,O], by flat offsets.

    In x flattened row-major to [B*Hp*Wp, C] (a bitcast), tap (i, j) of output pixel q is input
    row q + i*Wp + j, so the conv on the whole padded grid is one shift_matmul. The rows that
    land on the last kh-1 rows or kw-1 columns of an image read across its edge (or past the
    end, as zeros) and are garbage, cropped here, so their gradient is zero. The valid rows are
    exact: for output (h, w) with h + i < Hp and w + j < Wp, row q + d stays inside the same
    image. The garbage is the padded grid's excess over the output, Hp*Wp / (H'*W') - 1: 4% at
    96x96 with pad 1.
    """
    kh, kw, c, o = kernel.shape
    b, hp, wp, _ = x.shape
    n = b * hp * wp
    offsets = tuple(i * wp + j for i in range(kh) for j in range(kw))  # tap order = kernel's [kh, kw]
    y = shift_matmul(x.reshape(n, c), kernel.reshape(kh * kw, c, o), offsets)[offsets[-1] :]
    return y.reshape(b, hp, wp, o)[:, : hp - kh + 1, : wp - kw + 1, :]


def conv2d(x: jax.Array, kernel: jax.Array, pad: int, impl: str = "lax", pointwise_dot: bool = False) -> jax.Array:
    """Stride-1 convolution of x [B,H,W,C] with kernel [kh,kw,C,O], zero-padded by `pad` on every side.

    `impl` (model.conv_impl) only changes how it is computed: "lax" is XLA's convolution (a 1x1
    one as a dot, `pointwise`, with pointwise_dot: model.pointwise_dot),
    "patches" one dot of the im2col matrix [B*H'*W', kh*kw*C] with the kernel as [kh*kw*C, O],
    "taps" kh*kw dots [B*H'*W', C] x [C, O] of shifted views, summed; "auto" patches where O >=
    AUTO_MIN_OUTPUTS, lax below; "shift" the taps as row offsets of the flattened padded input
    (conv2d_shift), on the whole padded grid, cropped. The dot forms differentiate into dots (and
    slice/pad), which XLA:CPU hands to YNNPACK, unlike its convolution backward.
    """
    if impl not in DOT_IMPLS:
        raise ValueError(f"conv impl: expected {'|'.join(DOT_IMPLS)}, found {impl!r}")
    if impl == "auto":
        # The im2col matrix costs kh*kw*C floats per output pixel for 2*kh*kw*C*O FLOPs: with few
        # outputs O the dot is memory-bound on it, and XLA's convolution is left to do the layer.
        impl = "patches" if kernel.shape[-1] >= AUTO_MIN_OUTPUTS else "lax"
    kernel = kernel.astype(x.dtype)
    if impl == "lax" and pointwise_dot and kernel.shape[:2] == (1, 1) and not pad:
        return pointwise(x, kernel[0, 0])
    if pad:
        x = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    if impl == "lax":
        return jax.lax.conv_general_dilated(x, kernel, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    if impl == "shift":
        return conv2d_shift(x, kernel)
    kh, kw, c, o = kernel.shape
    b, hp, wp, _ = x.shape
    h, w = hp - kh + 1, wp - kw + 1
    views = [x[:, i : i + h, j : j + w, :] for i in range(kh) for j in range(kw)]  # tap order = kernel's [kh, kw]
    if impl == "patches":
        cols = views[0] if len(views) == 1 else jnp.concatenate(views, axis=-1)
        return matmul(cols.reshape(b * h * w, kh * kw * c), kernel.reshape(kh * kw * c, o)).reshape(b, h, w, o)
    taps = kernel.reshape(kh * kw, c, o)
    y = sum(matmul(v.reshape(b * h * w, c), taps[t]) for t, v in enumerate(views))
    return y.reshape(b, h, w, o)


def interleave_phases(y: jax.Array, h: int, w: int, o: int) -> jax.Array:
    """[B, h+1, w+1, 4*O], the folded 2x2 conv's 4 phases, -> [B, 2h, 2w, O]: output (2i+a, 2j+b) is phase (a, b) at (i+a, j+b)."""
    b = y.shape[0]
    y = y.reshape(b, h + 1, w + 1, 2, 2, o)
    rows = [jnp.stack([y[:, a : a + h, bb : bb + w, a, bb] for bb in range(2)], axis=3) for a in range(2)]
    return jnp.stack(rows, axis=2).reshape(b, 2 * h, 2 * w, o)


def fold_upsample2_kernel(kernel: jax.Array) -> jax.Array:
    """A 3x3 kernel [3, 3, C, O] -> the 2x2 kernel [2, 2, C, 4*O] of "nearest x2 upsample, then that conv" on the low-res grid.

    Each of the 4 output phases (a, b) is a 2x2 conv of the input with a kernel folded from the
    3x3 one, so the layer costs 4 taps per output pixel instead of 9 (2.25x fewer FLOPs, forward
    and backward) and computes exactly the same function (interleave_phases puts the phases back)."""
    c, o = kernel.shape[2:]
    return jnp.einsum("ati,bsj,ijco->tscabo", _PHASE_TAPS, _PHASE_TAPS, kernel).reshape(2, 2, c, 4 * o)


def layer(x, kernel, bias, gate, *, pad: int, relu: bool, phases: int, impl: str = "lax", pointwise_dot: bool = False):
    """conv2d(x, kernel, pad), its 4 phases interleaved if `phases` == 4 (a folded x2 layer), + bias [O],
    then ReLU if `relu`, then times gate [B, O] tiled over space (if given): [B, H', W', O].

    The reference of every decoder layer (iga_jax.ops.conv and upsample2_conv3x3)."""
    y = conv2d(x, kernel, pad, impl, pointwise_dot)
    if phases == 4:
        _, h, w, _ = y.shape
        y = interleave_phases(y, h - 1, w - 1, bias.shape[0])
    y = bias_add(y, bias)
    y = jax.nn.relu(y) if relu else y
    return y if gate is None else y * tile_hw(gate, y.shape[1], y.shape[2])
