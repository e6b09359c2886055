"""OWL-ViT dense-map tower -> vision.onnx with torch.onnx.export, checked against transformers.

The dense map is what the feature cache holds: `OwlViTForObjectDetection.image_embedder`,
i.e. post_layernorm(last_hidden_state), then layer_norm(patch_tokens * class_token), reshaped to
[B, h, w, D]. `interpolate_pos_encoding=True` lets one checkpoint run at another input size
(384 px -> 12x12 for B/32, the controller's fast mode).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from export.parity import TOLERANCE, check_parity

INPUT_NAME = "pixel_values"  # [B, 3, S, S] float32, CLIP-normalised
OUTPUT_NAME = "features"  # [B, h, w, D] float32
OPSET = 17


def _dense_tower(model: Any, interpolate: bool):
    import torch

    class DenseMap(torch.nn.Module):
        def __init__(self, det):
            super().__init__()
            self.det = det

        def forward(self, pixel_values):
            return self.det.image_embedder(pixel_values=pixel_values, interpolate_pos_encoding=interpolate)[0]

    return DenseMap(model).eval()


def export_vision(
    model: Any,
    size: int,
    path: str | os.PathLike,
    *,
    opset: int = OPSET,
    tolerance: float = TOLERANCE,
) -> dict[str, Any]:
    """Export a loaded `OwlViTForObjectDetection` at input size `size`; returns its card entry."""
    import torch

    cfg = model.config.vision_config
    patch = int(cfg.patch_size)
    if size % patch:
        raise ValueError(f"--vision-size {size} is not a multiple of the patch size {patch}")
    grid = size // patch
    interpolate = size != int(cfg.image_size)
    tower = _dense_tower(model, interpolate)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    dummy = torch.zeros(1, 3, size, size)
    with torch.no_grad():
        torch.onnx.export(
            tower,
            (dummy,),
            str(tmp),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "B"}, OUTPUT_NAME: {0: "B"}},
            opset_version=opset,
            dynamo=False,  # the legacy exporter: no onnxscript needed, matched to 2e-5 (docs/DESIGN.md)
            external_data=False,
        )

    def reference(feeds):
        with torch.no_grad():
            return tower(torch.from_numpy(feeds[INPUT_NAME])).numpy()

    def make_inputs(batch: int, seed: int):
        # Roughly the range of CLIP-normalised pixels.
        rng = np.random.default_rng(seed)
        return {INPUT_NAME: rng.normal(0, 1, (batch, 3, size, size)).astype(np.float32)}

    try:
        parity = check_parity("vision.onnx", str(tmp), reference, make_inputs, tolerance=tolerance)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    dim = int(cfg.hidden_size)
    return {
        "file": path.name,
        "input_name": INPUT_NAME,
        "output_name": OUTPUT_NAME,
        "input_shape": ["B", 3, size, size],
        "output_shape": ["B", grid, grid, dim],
        "input_size": size,
        "patch_size": patch,
        "opset": opset,
        "exporter": f"torch.onnx.export (legacy) torch {torch.__version__}",
        "parity": parity,
    }
