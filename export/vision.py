"""A vision encoder's dense-map tower -> vision.onnx with torch.onnx.export, checked against PyTorch.

Any encoder of iga_jax.encoders works: its `tower()` is the torch module pixels [B, 3, S, S] ->
[B, h, w, D] that the feature cache was computed with (OWL-ViT's image_embedder with
interpolated position embeddings at other sizes; EfficientNet-Lite0's stride-32 / stride-16
maps), and iga_jax.encoders.onnx_tower writes it the one way the cache builder's onnxruntime
runtime does too.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax.encoders.onnx_tower import INPUT_NAME, OPSET, OUTPUT_NAME, write_onnx
from iga_jax.export.parity import TOLERANCE, write_checked


def export_vision(
    enc: Any,
    path: str | os.PathLike,
    *,
    opset: int = OPSET,
    tolerance: float = TOLERANCE,
) -> dict[str, Any]:
    """Export a loaded vision encoder (iga_jax.encoders.VisionEncoder) at its input size; returns its card entry."""
    import torch

    size = int(enc.image_size)
    h, w, dim = (int(x) for x in enc.grid)
    tower = enc.tower().eval()
    path = Path(path)

    def reference(feeds):
        with torch.no_grad():
            return tower(torch.from_numpy(feeds[INPUT_NAME])).numpy()

    def make_inputs(batch: int, seed: int):
        # Roughly the range of normalised pixels (both encoders' inputs are centred, unit-ish scale).
        rng = np.random.default_rng(seed)
        return {INPUT_NAME: rng.normal(0, 1, (batch, 3, size, size)).astype(np.float32)}

    parity, _ = write_checked(path, lambda tmp: write_onnx(tower, size, tmp, opset=opset), reference, make_inputs, tolerance=tolerance)
    return {
        "file": path.name,
        "input_name": INPUT_NAME,
        "output_name": OUTPUT_NAME,
        "input_shape": ["B", 3, size, size],
        "output_shape": ["B", h, w, dim],
        "input_size": size,
        "stride": size // h,
        "opset": opset,
        "exporter": f"torch.onnx.export (legacy) torch {torch.__version__}",
        "parity": parity,
    }
