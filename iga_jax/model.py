"""The IGANet decoder (flax.nnx).

    vision [B, h, w, Dv] --1x1 stem--> [B, h, w, C0]
        for each block i:  (nearest upsample x s_i) -> 3x3 conv -> ReLU -> (fuse with g if i fused)
    --1x1 conv--> logits [B, H, W]          affordance = ReLU(logits)

The instruction embedding g [B, Dt] goes through one Dense layer per fused block (to that
block's width), is tiled over space by broadcasting, and is combined elementwise with the
block's output. The paper's fusion is the Hadamard product, at three consecutive blocks;
`fusion` selects the CLIPort-style alternatives for ablation.

Upsampling is nearest-neighbour: by default each "x2 upsample, 3x3 conv" pair is computed as
four folded 2x2 convs on the low-resolution grid (`ops.upsample2_conv3x3`, the same function with
2.25x fewer FLOPs); `upsample_impl=repeat` materialises the upsampled input with `jnp.repeat`.
Both export to ONNX with a symbolic batch and have a cheap backward pass on CPU, unlike
conv-transpose (see docs/DESIGN.md).

Every layer is an op of iga_jax.ops (convolution, bias, ReLU and the Hadamard gate together),
which computes it with oneDNN on CPU or the jax.lax reference elsewhere; `conv_impl` is that
runtime choice (the parameters and the function are the same whatever it is).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from iga_jax import ops
from iga_jax.config import FUSIONS, ModelConfig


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
        # [B, C] -> [B, H, W, C]: the "tile to the spatial size" of the paper (ops.tile_hw: a broadcast
        # whose gradient is a dot, not XLA's reduction).
        h, w = x.shape[1], x.shape[2]
        if self.kind == "mult":
            return x * ops.tile_hw(self.gate(g), h, w)
        if self.kind == "film":
            return x * ops.tile_hw(self.gamma(g), h, w) + ops.tile_hw(self.beta(g), h, w)
        return x + ops.tile_hw(self.shift(g), h, w)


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
        # How the ops compute (iga_jax.ops; a runtime choice: not part of the parameters or the function).
        self.conv_impl = conv_impl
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
            # The Hadamard gate is part of the layer's op (fused with its ReLU where the kernel can);
            # the other fusions follow it.
            gate = fuser.gate(text) if fuser is not None and fuser.kind == "mult" else None
            if factor == 2 and self.upsample_impl == "subpixel":
                x = ops.upsample2_conv3x3(x, conv.kernel[...], conv.bias[...], self.conv_impl, relu=True, gate=gate)
            else:
                x = self._conv(conv, upsample_nearest(x, factor), relu=True, gate=gate)
            if fuser is not None and gate is None:
                x = fuser(x, text)
        # Logits in float32 whatever the compute dtype: the softmax cross-entropy over ~9k pixels
        # needs float32's range and precision.
        return self._conv(self.head, x)[..., 0].astype(jnp.float32)

    def _conv(self, conv: nnx.Conv, x: jax.Array, relu: bool = False, gate: jax.Array | None = None) -> jax.Array:
        """A SAME, stride-1 nnx.Conv of this model as an op (its params, not flax's call)."""
        return ops.conv(x, conv.kernel[...], conv.bias[...], self.conv_impl, relu=relu, gate=gate, pointwise_dot=self.pointwise_dot)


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
