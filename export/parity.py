"""Parity of an exported ONNX model against its reference implementation.

The error is relative to the reference's scale, max|onnx - ref| / max|ref|: an elementwise
relative error is meaningless where the reference crosses zero (ReLU maps, normalised features).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax.errors import ExportError

TOLERANCE = 1e-4  # max relative error allowed between ONNX and the reference


def rel_error(got: np.ndarray, ref: np.ndarray) -> float:
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    if got.shape != ref.shape:
        return float("inf")
    if not np.isfinite(got).all():
        return float("inf")
    scale = float(np.abs(ref).max())
    return float(np.abs(got - ref).max() / max(scale, 1e-12))


def check_parity(
    name: str,
    onnx_path: str,
    reference: Callable[[dict[str, np.ndarray]], np.ndarray],
    make_inputs: Callable[[int, int], dict[str, np.ndarray]],
    batches: Sequence[int] = (1, 4),
    tolerance: float = TOLERANCE,
) -> dict[str, float]:
    """Run the ONNX model and the reference on the same random inputs at each batch size.

    Raises ExportError naming the batch and the error when any exceeds `tolerance`; returns
    {"batch1": err, "batch4": err, "tolerance": tol} for the model card.
    """
    import onnxruntime as ort

    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    out_name = sess.get_outputs()[0].name
    result: dict[str, float] = {}
    for i, b in enumerate(batches):
        feeds = make_inputs(b, i)
        got = sess.run([out_name], feeds)[0]
        ref = np.asarray(reference(feeds))
        err = rel_error(got, ref)
        if not err <= tolerance:
            raise ExportError(
                f"{name}: ONNX output differs from the reference at batch {b}: max relative error {err:.3g} "
                f"> {tolerance:g} (shapes {got.shape} vs {ref.shape}); the export was not written"
            )
        result[f"batch{b}"] = err
    result["tolerance"] = tolerance
    return result


def write_checked(
    path: str | os.PathLike,
    write: Callable[[Path], None],
    reference: Callable[[dict[str, np.ndarray]], np.ndarray],
    make_inputs: Callable[[int, int], dict[str, np.ndarray]],
    *,
    tolerance: float = TOLERANCE,
    slim: bool = False,
) -> tuple[dict[str, float], dict[str, Any] | None]:
    """The one export step: `write` the ONNX model to a temporary name beside `path`, check its parity
    (and, with `slim`, slim it and check again), and only then rename it to `path`. A failed check
    leaves no file. Returns (parity, the slimming record or None)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    slimmed = None
    try:
        write(tmp)
        parity = check_parity(path.name, str(tmp), reference, make_inputs, tolerance=tolerance)
        if slim:
            from iga_jax.export.slim import slim_onnx

            slimmed = slim_onnx(tmp)
            slimmed["parity_before"] = parity
            parity = check_parity(f"{path.name} (slimmed)", str(tmp), reference, make_inputs, tolerance=tolerance)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return parity, slimmed
