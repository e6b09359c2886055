"""metrics.jsonl and TensorBoard (tensorboardX), kept consistent across resumes.

On resume, rows logged after the restored checkpoint (by the process that was killed) are
dropped from metrics.jsonl and purged from TensorBoard, so the log of a resumed run equals
the log of an uninterrupted one.

On a full disk, the writer threads of orbax (absl ERROR logs with tracebacks) and tensorboardX
(a thread exception, then an atexit one) would each print their own traceback beside the CLI's
one-line DiskFullError. `quiet_writer_threads` folds them: they are counted in `FOLDED`, not
printed, and `disk_full_note` (train/cli.py's error_note, which iga_jax/cli.py appends to its one
line) gives the count. Anything else they report is printed as before.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax import io

FOLDED: Counter = Counter()  # writer-thread reports of a full disk, silenced: {"orbax": n, "tensorboardX": n}
DISK_FULL = threading.Event()  # set once a full disk was seen; later writer-thread failures are its echoes
_RESOURCE_EXHAUSTED = "RESOURCE_EXHAUSTED"  # tensorstore's (orbax's) wording for ENOSPC from its own threads
_installed = False


def _text_says_disk_full(text: str) -> bool:
    return _RESOURCE_EXHAUSTED in text or io.is_disk_full(OSError(text))


def _exc_says_disk_full(e: BaseException | None) -> bool:
    if e is None:
        return False
    return io.is_disk_full(e) or _text_says_disk_full("".join(traceback.format_exception_only(type(e), e)))


class _OrbaxDiskFull(logging.Filter):
    """Drops orbax's error records that report (or follow) a full disk."""

    def filter(self, record: logging.LogRecord) -> bool:
        if "orbax" not in record.pathname or record.levelno < logging.WARNING:
            return True
        exc = record.exc_info[1] if record.exc_info else None
        if _exc_says_disk_full(exc) or _text_says_disk_full(record.getMessage()):
            DISK_FULL.set()
        if not DISK_FULL.is_set():
            return True
        FOLDED["orbax"] += 1
        return False


def _from_tensorboardx(obj) -> bool:
    return type(obj).__module__.startswith("tensorboardX") or getattr(obj, "__module__", "").startswith("tensorboardX")


def quiet_writer_threads() -> None:
    """Fold the writer threads' disk-full tracebacks (idempotent; see the module docstring)."""
    global _installed
    if _installed:
        return
    _installed = True
    try:
        import absl.logging  # noqa: F401 - absl must create its own "absl" logger before the filter goes on it
    except ImportError:
        pass
    logging.getLogger("absl").addFilter(_OrbaxDiskFull())  # orbax logs through absl's logger
    prev_thread_hook, prev_unraisable = threading.excepthook, sys.unraisablehook

    def thread_hook(args):
        if _from_tensorboardx(args.thread) and (_exc_says_disk_full(args.exc_value) or DISK_FULL.is_set()):
            DISK_FULL.set()
            FOLDED["tensorboardX"] += 1
            return
        prev_thread_hook(args)

    def unraisable_hook(u):
        # tensorboardX's atexit flush of a writer whose thread died on the full disk ("handle is closed").
        if _from_tensorboardx(u.object) and (_exc_says_disk_full(u.exc_value) or DISK_FULL.is_set()):
            FOLDED["tensorboardX"] += 1
            return
        prev_unraisable(u)

    threading.excepthook, sys.unraisablehook = thread_hook, unraisable_hook


def disk_full_note() -> str:
    """Once the command has reported a full disk: the writer-thread reports folded so far ("" if none).
    From here on a writer thread's failure is that error's echo (tensorboardX's atexit flush comes
    after the error line), so it is folded too."""
    DISK_FULL.set()
    n = sum(FOLDED.values())
    return f" ({n} writer-thread reports of it folded: {dict(FOLDED)})" if n else ""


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

            quiet_writer_threads()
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
