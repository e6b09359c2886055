"""The IGANet decoder (flax.nnx).

    vision [B, h, w, Dv] --1x1 stem--> [B, h, w, C0]
        for each block i:  (nearest upsample x s_i) -> 3x3 conv -> ReLU -> (fuse with g if i fused)
    --1x1 conv--> logits [B, H, W]          affordance = ReLU(logits)

The instruction embedding g [B, Dt] goes through one Dense layer per fused block (to that
block's width), is tiled over space by broadcasting, and is combined elementwise with the
block's output. The paper's fusion is the Hadamard product, at three consecutive blocks;
`fusion` selects the CLIPort-style alternatives for ablation.

Upsampling is nearest-neighbour: by default each "x2 upsample, 3x3 conv" pair is computed as
four folded 2x2 convs on the low-resolution grid (`upsample2_conv3x3`, the same function with
2.25x fewer FLOPs); `upsample_impl=repeat` materialises the upsampled input with `jnp.repeat`.
Both export to ONNX with a symbolic batch and have a cheap backward pass on CPU, unlike
conv-transpose (see docs/DESIGN.md).

`conv_impl` picks how every convolution is computed, the parameters and the function being the
same: `onednn` (the default: oneDNN, forward and both backward passes, called from the compiled
step through XLA FFI, iga_jax/onednn.py; lax where it cannot load), `lax` (XLA's convolution), `patches` (the kh*kw shifted views concatenated along channels,
then one dot with the [kh*kw*C, O] kernel), `taps` (one [C, O] dot per tap, summed), `auto`
(patches for the wide layers, lax for the narrow ones) or `shift` (taps over the padded map
flattened to rows, where a tap is a row offset: no im2col and no strided copies; conv2d_shift). The dot
forms put the convolutions and their backward passes (dots as well) on the matmul path that the
YNNPACK dot fusion (iga_jax/__init__.py) accelerates; docs/BENCHMARKS.md, issue 17, has the numbers.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
from flax import nnx

from iga_jax.config import CONV_IMPLS, FUSIONS, ModelConfig


class Fusion(nnx.Module):
    """Combines decoder features x [B, H, W, C] with an instruction embedding g [B, Dt]."""

    def __init__(self, text_dim: int, width: int, kind: str, *, rngs: nnx.Rngs, dtype=jnp.float32):
        if kind not in FUSIONS or kind == "none":
            raise ValueError(f"Fusion kind must be one of mult|film|add, got {kind!r}")
        self.kind = kind
        if kind == "mult":
            # Bias 1: the gate starts near identity. With a zero bias the product of three
            # small random gates shrinks the signal ~Dt^-1.5 and training stalls at init.
            self.gate = nnx.Linear(text_dim, width, bias_init=nnx.initializers.ones, dtype=dtype, rngs=rngs)
        elif kind == "film":
            self.gamma = nnx.Linear(text_dim, width, bias_init=nnx.initializers.ones, dtype=dtype, rngs=rngs)
            self.beta = nnx.Linear(text_dim, width, dtype=dtype, rngs=rngs)
        else:  # add
            self.shift = nnx.Linear(text_dim, width, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, g: jax.Array) -> jax.Array:
        # [B, C] -> [B, H, W, C]: the "tile to the spatial size" of the paper (tile_hw: a broadcast
        # whose gradient is a dot, not XLA's reduction).
        h, w = x.shape[1], x.shape[2]
        if self.kind == "mult":
            return x * tile_hw(self.gate(g), h, w)
        if self.kind == "film":
            return x * tile_hw(self.gamma(g), h, w) + tile_hw(self.beta(g), h, w)
        return x + tile_hw(self.shift(g), h, w)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def tile_hw(v: jax.Array, h: int, w: int) -> jax.Array:
    """v [B, C] broadcast over space to [B, h, w, C], with the gradient (dy summed over h and w) as one batched dot.

    Autodiff's transpose of the broadcast is a reduce_sum of dy [B, h, w, C] over h and w, a column
    reduction that XLA:CPU runs as reduce-window trees; and because the gate's Dense bias sums that
    result once more over B, XLA fused the product dy * x into two reductions that each read both
    big tensors. ones [B, 1, h*w] @ dy [B, h*w, C] is the same sum as one batched dot, and the bias
    then sums only the small [B, C]: on the demo's three gated layers at batch 16, 6.6 ms against
    31 ms, alone, and the train step 0.87-0.90x (docs/BENCHMARKS.md, issue 17, session 10).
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
_PHASE_TAPS = jnp.array([[[1, 0, 0], [0, 1, 1]], [[1, 1, 0], [0, 0, 1]]], jnp.float32)  # [phase a, tap t, kernel row]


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
    the b16 step (docs/BENCHMARKS.md, issue 17). ones [1, B*H*W] @ dy [B*H*W, O] is the same sum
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

    `impl` (model.conv_impl) only changes how it is computed: "onednn" is oneDNN's (iga_jax.onednn.conv,
    float32 only: resolve_conv_impl gives a bfloat16 model lax), "lax" is XLA's convolution (a 1x1
    one as a dot, `pointwise`, with pointwise_dot: model.pointwise_dot),
    "patches" one dot of the im2col matrix [B*H'*W', kh*kw*C] with the kernel as [kh*kw*C, O],
    "taps" kh*kw dots [B*H'*W', C] x [C, O] of shifted views, summed; "auto" patches where O >=
    AUTO_MIN_OUTPUTS, lax below; "shift" the taps as row offsets of the flattened padded input
    (conv2d_shift), on the whole padded grid, cropped. The dot forms differentiate into dots (and
    slice/pad), which XLA:CPU hands to YNNPACK, unlike its convolution backward.
    """
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv impl: expected {'|'.join(CONV_IMPLS)}, found {impl!r}")
    if impl == "auto":
        # The im2col matrix costs kh*kw*C floats per output pixel for 2*kh*kw*C*O FLOPs: with few
        # outputs O the dot is memory-bound on it, and XLA's convolution is left to do the layer.
        impl = "patches" if kernel.shape[-1] >= AUTO_MIN_OUTPUTS else "lax"
    kernel = kernel.astype(x.dtype)
    if impl == "lax" and pointwise_dot and kernel.shape[:2] == (1, 1) and not pad:
        return pointwise(x, kernel[0, 0])
    if impl == "onednn":
        from iga_jax import onednn  # the compiled kernel loads on first use, not at import

        return onednn.conv(x, kernel, pad)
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


def resolve_conv_impl(impl: str, dtype) -> str:
    """The conv_impl a model built with `impl` and compute dtype `dtype` runs.

    "onednn" (the default) becomes "lax", the same function, where its kernel cannot be built
    or loaded here (one warning says why: iga_jax.onednn.available), and for a bfloat16 model
    (the kernel is float32 only; bfloat16 convolutions measured slower on this CPU anyway,
    docs/BENCHMARKS.md).
    """
    if impl != "onednn":
        return impl
    if jnp.dtype(dtype) != jnp.float32:
        return "lax"
    from iga_jax import onednn

    reason = onednn.available()
    if reason is None:
        return "onednn"
    warnings.warn(f"model.conv_impl=onednn is unavailable here ({reason}); using lax, the same function, slower", RuntimeWarning, stacklevel=3)
    return "lax"


def upsample2_conv3x3(
    x: jax.Array, kernel: jax.Array, bias: jax.Array, impl: str = "lax", relu: bool = False, gate: jax.Array | None = None
) -> jax.Array:
    """conv3x3_SAME(upsample_nearest(x, 2)) + bias without materialising the upsampled input (then ReLU if `relu`).

    Each of the 4 output phases (a, b) is a 2x2 conv of x with a kernel folded from the 3x3 one,
    so the layer costs 4 taps per output pixel instead of 9 (2.25x fewer FLOPs, forward and
    backward) and computes exactly the same function: x [B,h,w,C] -> [B,2h,2w,O]. `gate` [B, O]
    (impl "onednn" with `relu` only) multiplies the result, tiled over space: the Hadamard fusion,
    computed with the interleave (onednn.conv_relu_gate).
    """
    b, h, w, c = x.shape
    o = kernel.shape[-1]
    # Fold in float32 (the params' dtype), then compute in x's dtype (bfloat16 with model.dtype).
    folded = jnp.einsum("ati,bsj,ijco->tscabo", _PHASE_TAPS, _PHASE_TAPS, kernel).reshape(2, 2, c, 4 * o).astype(x.dtype)
    if impl == "onednn":
        # The bias and ReLU go into the convolution (oneDNN applies them per output channel, and
        # each phase's channels carry the same bias): the phase interleave commutes with both.
        from iga_jax import onednn

        bias4 = jnp.tile(bias.astype(x.dtype), 4)
        if gate is not None:
            if not relu:
                raise ValueError("upsample2_conv3x3: a gate is fused only after the ReLU")
            return onednn.conv_relu_gate(x, folded, bias4, gate, 1, interleave=True)
        y = onednn.conv_bias(x, folded, bias4, 1, relu)
        return onednn.interleave_phases(y, h, w)  # _interleave_phases as row copies
    if gate is not None:
        raise ValueError(f"upsample2_conv3x3: a gate is fused only with impl onednn, found {impl!r}")
    y = conv2d(x, folded, 1, impl)  # [B, h+1, w+1, 4*O]: the 2x2 conv of the once-padded input
    y = bias_add(_interleave_phases(y, h, w, o), bias.astype(x.dtype))
    return jax.nn.relu(y) if relu else y


def _interleave_phases(y: jax.Array, h: int, w: int, o: int) -> jax.Array:
    """[B, h+1, w+1, 4*O], the folded 2x2 conv's 4 phases, -> [B, 2h, 2w, O]: output (2i+a, 2j+b) is phase (a, b) at (i+a, j+b)."""
    b = y.shape[0]
    y = y.reshape(b, h + 1, w + 1, 2, 2, o)
    rows = [jnp.stack([y[:, a : a + h, bb : bb + w, a, bb] for bb in range(2)], axis=3) for a in range(2)]
    return jnp.stack(rows, axis=2).reshape(b, 2 * h, 2 * w, o)


def upsample_nearest(x: jax.Array, factor: int) -> jax.Array:
    """[B, H, W, C] -> [B, H*f, W*f, C] by repetition (exports with a symbolic batch)."""
    if factor == 1:
        return x
    return jnp.repeat(jnp.repeat(x, factor, axis=1), factor, axis=2)


class IGANet(nnx.Module):
    """Vision patch features + instruction embedding -> affordance logits [B, H, W]."""

    def __init__(
        self,
        *,
        feat_dim: int,
        text_dim: int,
        stem_width: int,
        widths: tuple[int, ...],
        upsample: tuple[int, ...],
        fuse_blocks: tuple[int, ...],
        fusion: str,
        rngs: nnx.Rngs,
        upsample_impl: str = "subpixel",
        dtype: str = "float32",
        conv_impl: str = "lax",
        pointwise_dot: bool = False,
    ):
        self.upsample = tuple(upsample)
        self.upsample_impl = upsample_impl
        self.conv_impl = resolve_conv_impl(conv_impl, dtype)
        self.pointwise_dot = pointwise_dot
        # Params stay float32 (the optimiser state and checkpoints do not change); `dtype` is the
        # compute dtype of every conv and dense layer (bfloat16: see docs/BENCHMARKS.md).
        self.dtype = jnp.dtype(dtype)
        dt = self.dtype
        self.stem = nnx.Conv(feat_dim, stem_width, kernel_size=(1, 1), dtype=dt, rngs=rngs)
        chans = (stem_width, *widths)
        self.blocks = nnx.List(
            [nnx.Conv(chans[i], chans[i + 1], kernel_size=(3, 3), padding="SAME", dtype=dt, rngs=rngs) for i in range(len(widths))]
        )
        # Only fused blocks own a Dense layer; `fused` maps block index -> position in `fusers`.
        self.fused = tuple(sorted(set(fuse_blocks))) if fusion != "none" else ()
        self.fusers = nnx.List([Fusion(text_dim, widths[i], fusion, dtype=dt, rngs=rngs) for i in self.fused])
        self.head = nnx.Conv(widths[-1], 1, kernel_size=(1, 1), dtype=dt, rngs=rngs)

    @classmethod
    def from_config(cls, cfg: ModelConfig, seed: int = 0) -> IGANet:
        return cls(
            feat_dim=cfg.feat_dim,
            text_dim=cfg.text_dim,
            stem_width=cfg.stem_width,
            widths=cfg.widths,
            upsample=cfg.upsample,
            fuse_blocks=cfg.fuse_blocks,
            fusion=cfg.fusion,
            rngs=nnx.Rngs(seed),
            upsample_impl=cfg.upsample_impl,
            dtype=cfg.dtype,
            conv_impl=cfg.conv_impl,
            pointwise_dot=cfg.pointwise_dot,
        )

    def __call__(self, vision: jax.Array, text: jax.Array) -> jax.Array:
        """vision [B, h, w, Dv], text [B, Dt] -> logits [B, H, W] (H = h * prod(upsample))."""
        x = self._conv(self.stem, vision.astype(self.dtype), relu=True)
        for i, (conv, factor) in enumerate(zip(self.blocks, self.upsample, strict=True)):
            fuser = self.fusers[self.fused.index(i)] if i in self.fused else None
            # The Hadamard gate goes into the oneDNN layer itself (one C++ pass each way with the
            # ReLU's mask and the x2 interleave, onednn.conv_relu_gate): the same function.
            gate = fuser.gate(text) if fuser is not None and fuser.kind == "mult" and self.conv_impl == "onednn" else None
            if factor == 2 and self.upsample_impl == "subpixel":
                x = upsample2_conv3x3(x, conv.kernel[...], conv.bias[...], self.conv_impl, relu=True, gate=gate)
            else:
                x = self._conv(conv, upsample_nearest(x, factor), relu=True, gate=gate)
            if fuser is not None and gate is None:
                x = fuser(x, text)
        # Logits in float32 whatever the compute dtype: the softmax cross-entropy over ~9k pixels
        # needs float32's range and precision.
        return self._conv(self.head, x)[..., 0].astype(jnp.float32)

    def _conv(self, conv: nnx.Conv, x: jax.Array, relu: bool = False, gate: jax.Array | None = None) -> jax.Array:
        """A SAME, stride-1 nnx.Conv of this model (then ReLU if `relu`, then times `gate` [B, O] if given: onednn only), computed the configured way (same params)."""
        k, bias = conv.kernel[...], conv.bias[...].astype(x.dtype)
        if self.conv_impl == "onednn":  # bias and ReLU inside the convolution, the bias gradient in its kernel gradient
            from iga_jax import onednn

            if gate is not None:
                if not relu:
                    raise ValueError("a gate is fused into the convolution only after its ReLU")
                return onednn.conv_relu_gate(x, k.astype(x.dtype), bias, gate, k.shape[0] // 2)
            return onednn.conv_bias(x, k.astype(x.dtype), bias, k.shape[0] // 2, relu)
        if gate is not None:
            raise ValueError(f"a gate is fused into the convolution only with conv_impl onednn, found {self.conv_impl!r}")
        # Not flax's own call (the same conv and bias): bias_add's backward is a dot, not XLA's
        # reduce-window tree.
        y = bias_add(conv2d(x, k, k.shape[0] // 2, self.conv_impl, self.pointwise_dot), bias)
        return jax.nn.relu(y) if relu else y


def affordance(logits: jax.Array, activation: str = "relu_softmax_fallback") -> jax.Array:
    """The map head on the logits [B, H, W], as iga_jax.bundle.affordance_map runs it on the robot.

    "relu" is the paper's ReLU of the 1x1-conv logits; "spatial_softmax" the distribution the
    cross-entropy trains, scaled to a peak of 1. That loss fixes the logits only up to a constant,
    so their ReLU may be zero everywhere: the default is the ReLU, with the softmax where the ReLU
    is all zero (see iga_jax.bundle.MAP_ACTIVATIONS)."""
    top = logits.max(axis=(-2, -1), keepdims=True)
    if activation == "relu":
        return jax.nn.relu(logits)
    if activation == "spatial_softmax":
        return jnp.exp(logits - top)
    if activation == "relu_softmax_fallback":
        return jnp.where(top > 0, jax.nn.relu(logits), jnp.exp(logits - top))
    raise ValueError(f"map activation: expected relu_softmax_fallback, spatial_softmax or relu, found {activation!r}")
