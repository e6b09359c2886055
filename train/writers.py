"""metrics.jsonl and TensorBoard (tensorboardX), kept consistent across resumes.

On resume, rows logged after the restored checkpoint (by the process that was killed) are
dropped from metrics.jsonl and purged from TensorBoard, so the log of a resumed run equals
the log of an uninterrupted one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax import io


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a torn last line from a killed writer
    return rows


def heatmap_panel(target: np.ndarray, pred: np.ndarray, size: int = 128) -> np.ndarray:
    """[H, W] ground truth and prediction -> one RGB uint8 image [size, 2*size+4, 3], GT left."""

    def colour(m: np.ndarray) -> np.ndarray:
        m = np.asarray(m, np.float32)
        m = (m - m.min()) / max(float(m.max() - m.min()), 1e-12)
        img = cv2.applyColorMap((m * 255).astype(np.uint8), cv2.COLORMAP_JET)
        return cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)[..., ::-1]

    gap = np.full((size, 4, 3), 255, np.uint8)
    return np.concatenate([colour(target), gap, colour(pred)], axis=1)


class MetricWriter:
    def __init__(self, workdir: str | Path, resume_step: int | None = None, tensorboard: bool = True):
        self.path = Path(workdir) / "metrics.jsonl"
        if resume_step is not None:
            keep = [r for r in read_metrics(self.path) if r.get("step", 0) <= resume_step]
            io.atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in keep))
        self._f = open(self.path, "a")
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            kwargs = {"purge_step": resume_step + 1} if resume_step is not None else {}
            self.tb = SummaryWriter(str(Path(workdir) / "tb"), **kwargs)

    def write(self, row: dict[str, Any]) -> None:
        self._f.write(json.dumps(row) + "\n")
        self._f.flush()
        if self.tb is not None:
            step = row["step"]
            prefix = row.get("split", "train")
            for k, v in row.items():
                if k not in ("step", "split") and isinstance(v, int | float) and np.isfinite(v):
                    self.tb.add_scalar(f"{prefix}/{k}", v, step)

    def images(self, tag: str, panels: list[np.ndarray], step: int) -> None:
        if self.tb is not None and panels:
            self.tb.add_image(tag, np.concatenate(panels, axis=0), step, dataformats="HWC")

    def close(self) -> None:
        self._f.close()
        if self.tb is not None:
            self.tb.close()
