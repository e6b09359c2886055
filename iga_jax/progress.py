"""Progress for people: a tqdm bar on a terminal; off one (a log file, CI), plain lines or nothing.

A bar redrawn with carriage returns is noise in a log file, so `progress_bar` shows only on a terminal
(tqdm's `disable=None`). A long job that must say how it is doing in a log too, `iga train`,
uses `Reporter`: the bar on a terminal, one line per interval elsewhere.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, TextIO


def progress_bar(total: int | None = None, *, desc: str, unit: str, enabled: bool = True, initial: int = 0, iterable: Iterable | None = None):
    """A tqdm bar on stderr, shown on a terminal only; `enabled=False` hides it everywhere."""
    from tqdm import tqdm

    return tqdm(iterable, total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr,
                disable=None if enabled else True)


def run_jobs(fn: Callable[[Any], Any], jobs: Sequence[Any], *, workers: int, desc: str, unit: str, progress: bool = True,
             chunksize: int = 1) -> list[Any]:
    """`[fn(j) for j in jobs]`, in order, in `workers` spawned processes (a clean interpreter each:
    no inherited pybullet or thread state) or in this one, with a bar that advances per job."""
    bar = progress_bar(len(jobs), desc=desc, unit=unit, enabled=progress)
    results = []
    try:
        if workers <= 1:
            for j in jobs:
                results.append(fn(j))
                bar.update()
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
                for r in ex.map(fn, jobs, chunksize=chunksize):
                    results.append(r)
                    bar.update()
    finally:
        bar.close()
    return results


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Reporter:
    """Step progress: the tqdm bar on a terminal; off one, a line per `line()` call with the step,
    the loss, the given metrics, the rate since the start and the time left."""

    def __init__(self, total: int, initial: int, desc: str, *, file: TextIO | None = None):
        self.file = file or sys.stderr
        self.total, self.initial, self.desc = total, initial, desc
        self.step, self.loss = initial, float("nan")
        self.t0 = time.perf_counter()
        self.tty = bool(getattr(self.file, "isatty", lambda: False)())
        self._bar = progress_bar(total, desc=desc, unit="step", initial=initial) if self.tty else None

    def update(self, step: int, loss: float) -> None:
        self.step, self.loss = step, loss
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(loss=f"{loss:.4f}")

    def line(self, metrics: dict[str, Any] | None = None) -> str | None:
        """Off a terminal, print (and return) one line for the current step."""
        if self.tty:
            return None
        dt = max(time.perf_counter() - self.t0, 1e-9)
        rate = (self.step - self.initial) / dt
        eta = (self.total - self.step) / rate if rate > 0 else float("inf")
        vals = " ".join(f"val_{k} {v:.4g}" for k, v in (metrics or {}).items() if isinstance(v, int | float) and not isinstance(v, bool))
        text = (f"{self.desc}: step {self.step}/{self.total} loss {self.loss:.4f}" + (f" {vals}" if vals else "")
                + f" {rate:.2f} steps/s ETA {_duration(eta) if eta != float('inf') else '?'}")
        print(text, file=self.file, flush=True)
        return text

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
