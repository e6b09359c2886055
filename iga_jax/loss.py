"""Pixel-wise cross-entropy between the ground-truth and predicted spatial distributions.

    L = - sum_(r,c) P_G(r,c) log P_A(r,c)

P_G is the ground-truth map normalised to sum to 1 over the pixels. P_A is the softmax of the
decoder's logits over all pixels of the map (the distribution the ReLU head is trained
through; see docs/DESIGN.md for how the ReLU map relates to it at inference time).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def normalize_target(target: jax.Array, eps: float = 1e-12) -> jax.Array:
    """[B, H, W] non-negative map -> P_G, summing to 1 per sample (uniform if empty)."""
    target = jnp.maximum(target, 0.0)
    total = target.sum(axis=(1, 2), keepdims=True)
    uniform = jnp.full_like(target, 1.0 / (target.shape[1] * target.shape[2]))
    return jnp.where(total > eps, target / jnp.maximum(total, eps), uniform)


def spatial_log_softmax(logits: jax.Array) -> jax.Array:
    """log P_A over the H*W pixels of each sample: [B, H, W] -> [B, H, W]."""
    b, h, w = logits.shape
    return jax.nn.log_softmax(logits.reshape(b, h * w), axis=-1).reshape(b, h, w)


def cross_entropy(logits: jax.Array, target: jax.Array) -> jax.Array:
    """Per-sample pixel-wise cross-entropy [B] between normalize(target) and softmax(logits)."""
    return -(normalize_target(target) * spatial_log_softmax(logits)).sum(axis=(1, 2))
