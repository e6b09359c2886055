"""IGANet decoder -> decoder.onnx with jax2onnx, symbolic batch "B", checked against JAX."""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import bundle as bundle_fmt
from iga_jax import ops
from iga_jax.config import ModelConfig
from iga_jax.export.parity import TOLERANCE, write_checked

INPUT_NAMES = ("vision", "text")
OUTPUT_NAME = "logits"
OPSET = 17  # onnxruntime >= 1.14 runs it everywhere; 13/17/23 all matched JAX (docs/DESIGN.md)


def export_decoder(
    model: Any,
    cfg: ModelConfig,
    path: str | os.PathLike,
    *,
    feat_hw: int | None = None,
    opset: int = OPSET,
    tolerance: float = TOLERANCE,
    slim: bool = False,
) -> dict[str, Any]:
    """Write `model` (an nnx IGANet) to `path` as one self-contained ONNX file; returns its card entry.

    `feat_hw` is the feature grid the bundle's vision tower produces (it differs from the
    training grid in the fast mode, e.g. 12x12 at 384 px); the decoder is convolutional, so the
    same weights run on either. The export fails (ExportError, nothing written) unless ONNX
    matches JAX at batch 1 and 4. With `slim`, the checked file is then run through onnxslim
    (export/slim.py) and the same parity gate runs again on the slimmed file, which is what ships:
    the entry's "parity" is the slimmed file's, "slimmed" records the tool and the node counts,
    with the original file's parity as "parity_before".
    """
    import jax
    import jax2onnx
    import onnx
    from flax import nnx

    hw = int(feat_hw or cfg.feat_hw)
    up = cfg.map_hw // cfg.feat_hw
    spec = dataclasses.replace(cfg, feat_hw=hw)
    # jax2onnx logs harmless serde warnings about shape values of constants; keep the CLI quiet.
    logging.getLogger("onnx_ir.serde").setLevel(logging.ERROR)
    # ONNX has no oneDNN custom call: trace the ops' reference (the same function; the parity
    # gate below checks the file against `model` as it runs here).
    with ops.reference_only():
        proto = jax2onnx.to_onnx(
            model,
            [("B", hw, hw, cfg.feat_dim), ("B", cfg.text_dim)],
            model_name="iga_decoder",
            opset=opset,
            input_names=list(INPUT_NAMES),
            output_names=[OUTPUT_NAME],
        )
    path = Path(path)

    @nnx.jit
    def forward(m, v, t):
        return m(v, t)

    def make_inputs(batch: int, seed: int) -> dict[str, np.ndarray]:
        x = spec.fake_inputs(batch, seed=seed + 1)
        return {k: np.asarray(jax.device_get(v)) for k, v in x.items()}

    def reference(f):
        return forward(model, f["vision"], f["text"])

    def write(tmp: Path) -> None:
        # One file, no .onnx.data sidecar: the decoder is a few MB, far below protobuf's 2 GB limit.
        onnx.save_model(proto, str(tmp), save_as_external_data=False)

    parity, slimmed = write_checked(path, write, reference, make_inputs, tolerance=tolerance, slim=slim)
    entry = {
        "file": path.name,
        "input_names": list(INPUT_NAMES),
        "output_name": OUTPUT_NAME,
        "inputs": {"vision": ["B", hw, hw, cfg.feat_dim], "text": ["B", cfg.text_dim]},
        "outputs": {OUTPUT_NAME: ["B", hw * up, hw * up]},
        "opset": opset,
        "exporter": f"jax2onnx {jax2onnx.__version__}" if hasattr(jax2onnx, "__version__") else "jax2onnx",
        "parity": parity,
        "activation": bundle_fmt.DEFAULT_MAP_ACTIVATION,  # the map head on these logits: iga_jax.bundle.affordance_map
    }
    if slimmed is not None:
        entry["slimmed"] = slimmed
    return entry
