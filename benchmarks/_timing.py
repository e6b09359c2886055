"""The one timing helper of benchmarks/: medians, alternating rounds, the load average, the machine.

    from _timing import alternate, load_average, machine_line, median_ms, ratio_medians

A script run as `python benchmarks/NAME.py` has this folder on sys.path, so `import _timing` works
from every script here without packaging.

Why alternating rounds: the project's machines are shared 2-core VMs whose speed moves by up to
35% within minutes. Two variants timed one after the other land on different stretches of that
drift; timed in turn, one call of each per round, they see the same machine, and the median of the
per-round ratios is steady where the absolute medians are not. Why the load average: it is the
one number that says how many other processes competed for the cores during a run, so every
figure in docs/PERFORMANCE.md carries it.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path


def median_ms(fn: Callable[[], object], steps: int, warmup: int = 1) -> float:
    """Median wall time of `steps` calls of fn() in ms, after `warmup` untimed calls.

    fn must block until its work is done (call `.block_until_ready()` on a jax result inside it)."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(steps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def alternate(fns: Mapping[str, Callable[[], object]], rounds: int, warmup: int = 1) -> dict[str, list[float]]:
    """Times each of `fns` once per round, in turn, for `rounds` rounds: {name: [seconds per round]}.

    The order rotates by one each round, so no variant always runs right after the same other one
    (a cache or a CPU frequency left warm by its neighbour would otherwise favour it every time)."""
    names = list(fns)
    for _ in range(warmup):
        for n in names:
            fns[n]()
    out: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        k = r % len(names) if names else 0
        for n in names[k:] + names[:k]:
            t = time.perf_counter()
            fns[n]()
            out[n].append(time.perf_counter() - t)
    return out


def ratio_medians(times: Mapping[str, list[float]], base: str) -> dict[str, float]:
    """The median over rounds of each variant's time over `base`'s in the same round (> 1: slower than base)."""
    ref = times[base]
    return {n: statistics.median(t / b for t, b in zip(ts, ref, strict=True)) for n, ts in times.items()}


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages, rounded to 0.01 ([] where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def load_line() -> str:
    """"load 1.23 / 1.10 / 0.98 (1 / 5 / 15 min)", for a printed report."""
    la = load_average()
    return "load " + " / ".join(f"{x:.2f}" for x in la) + " (1 / 5 / 15 min)" if la else "load n/a"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def machine() -> dict:
    """What the figures were measured on: CPU model, usable cores, memory, Python, and the versions of
    jax / jaxlib / torch / onnxruntime where the script has already imported them (this helper imports
    none of them, so a script that needs no framework does not pay for one)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    info: dict = {"cpu": _cpu_model(), "cores": cores, "mem_gib": _mem_gib(),
                  "python": platform.python_version(), "os": platform.platform()}
    for mod in ("jax", "jaxlib", "torch", "onnxruntime"):
        if mod in sys.modules:
            info[mod] = getattr(sys.modules[mod], "__version__", "?")
    return info


def machine_line() -> str:
    """One line for a printed report: the machine and the load average now."""
    m = machine()
    libs = ", ".join(f"{k} {m[k]}" for k in ("jax", "jaxlib", "torch", "onnxruntime") if k in m)
    return (f"{m['cpu']}, {m['cores']} cores, {m['mem_gib']} GiB, Python {m['python']}"
            + (f", {libs}" if libs else "") + f"; {load_line()}")
