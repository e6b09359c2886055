"""One way to write a vision tower to ONNX, shared by the cache builder's runtime and `iga export`.

    write_onnx(tower, size, path)   # torch module [B, 3, S, S] -> [B, h, w, D], symbolic batch "B"

The legacy exporter (dynamo=False, opset 17): no onnxscript needed, and matched to 2e-5
(docs/DESIGN.md). The encoder that runs its tower on onnxruntime for the cache and the bundle's
vision.onnx come from this one function, so cache and robot run the same graph.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

INPUT_NAME = "pixel_values"  # [B, 3, S, S] float32, the encoder's preprocessing (iga_jax.preprocess)
OUTPUT_NAME = "features"  # [B, h, w, D] float32
OPSET = 17


def write_onnx(tower: Any, size: int, path: str | os.PathLike, *, opset: int = OPSET) -> Path:
    """torch.onnx.export `tower` at input size `size` to `path` (written as is; callers rename atomically)."""
    import torch

    path = Path(path)
    dummy = torch.zeros(1, 3, size, size)
    with torch.no_grad():
        torch.onnx.export(
            tower,
            (dummy,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "B"}, OUTPUT_NAME: {0: "B"}},
            opset_version=opset,
            dynamo=False,
            external_data=False,
        )
    return path
