"""`iga export --slim`: onnxslim's graph cleanup of an exported ONNX file, in place.

onnxslim folds constants and shape arithmetic and removes redundant Transpose/Reshape/Unsqueeze
chains (the b32 decoder: 124 -> 89 nodes). onnxruntime's own level-ALL optimiser already does most
of this at session creation, so the measured gain is in the file and the session start, not the
run time (docs/BENCHMARKS.md, "ONNX Runtime options and slimming"). The caller re-runs its parity
gate on the slimmed file; this module only rewrites it and says what changed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from iga_jax.errors import ExportError

TOOL = "onnxslim"


def _io_signature(model: Any) -> dict[str, list[list[Any]]]:
    """Input/output names with their dims (symbolic ones by name): what the bundle card promises."""

    def dims(v):
        return [d.dim_param if d.dim_param else int(d.dim_value) for d in v.type.tensor_type.shape.dim]

    return {
        "inputs": [[v.name, dims(v)] for v in model.graph.input],
        "outputs": [[v.name, dims(v)] for v in model.graph.output],
    }


def slim_onnx(path: str | os.PathLike) -> dict[str, Any]:
    """Slim the single-file ONNX model at `path` in place (atomically); returns the card's record.

    Raises ExportError when onnxslim is not installed, fails, or changes the model's input/output
    names or dims (the controller checks those against the card, and the batch must stay symbolic).
    """
    try:
        import onnx
        import onnxslim
    except ImportError:
        raise ExportError("--slim needs onnxslim: pip install 'iga-jax[export]' (or onnxslim)") from None
    path = Path(path)
    model = onnx.load(str(path))
    before_io = _io_signature(model)
    nodes_before = len(model.graph.node)
    try:
        slimmed = onnxslim.slim(model)
    except Exception as e:  # noqa: BLE001 - onnxslim raises whatever its passes raise
        raise ExportError(f"{path.name}: onnxslim {onnxslim.__version__} failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if slimmed is None:
        raise ExportError(f"{path.name}: onnxslim {onnxslim.__version__} returned no model")
    after_io = _io_signature(slimmed)
    if after_io != before_io:
        raise ExportError(f"{path.name}: onnxslim changed the model's inputs/outputs from {before_io} to {after_io}; not slimmed")
    tmp = path.with_name(f".{path.name}.slim.tmp")
    try:
        onnx.save_model(slimmed, str(tmp), save_as_external_data=False)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return {
        "tool": TOOL,
        "version": onnxslim.__version__,
        "nodes_before": nodes_before,
        "nodes_after": len(slimmed.graph.node),
    }
