"""Peak memory of a command, split into anonymous and file-backed (memmapped cache) pages.

    python benchmarks/peak_memory.py -- iga train --config demo --cache CACHE --workdir RUN train.steps=30

`/usr/bin/time -v` reports the peak RSS only; a memmapped feature cache's pages count in RSS but
are file-backed page cache the kernel can drop, while what grows the heap is anonymous. This
polls /proc/PID/status of the command (every `--interval` s) for VmHWM (the kernel's own peak
RSS), and the largest RssAnon and RssFile seen. Prints one JSON line with the load average
before and after (timings and memory on a shared machine are taken under load: say so).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from _timing import load_average, machine  # this script's folder is on sys.path


def _status(pid: int) -> dict[str, int]:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in ("VmHWM", "RssAnon", "RssFile"):
                out[k] = int(v.split()[0])  # kB
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--interval", type=float, default=0.2, help="seconds between samples of /proc/PID/status (default 0.2)")
    p.add_argument("--label", default="", help="a name for the row")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="the command, after --")
    a = p.parse_args()
    cmd = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
    if not cmd:
        p.error("no command given (put it after --)")
    load0 = load_average()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd)
    peak = {"VmHWM": 0, "RssAnon": 0, "RssFile": 0}
    while proc.poll() is None:
        for k, v in _status(proc.pid).items():
            peak[k] = max(peak[k], v)
        time.sleep(a.interval)
    print(json.dumps({
        "label": a.label, "cmd": " ".join(cmd), "rc": proc.returncode, "wall_s": round(time.perf_counter() - t0, 1),
        "peak_rss_mb": round(peak["VmHWM"] / 1024, 1), "peak_anon_mb": round(peak["RssAnon"] / 1024, 1),
        "peak_file_mb": round(peak["RssFile"] / 1024, 1),
        "loadavg_before": load0, "loadavg_after": load_average(), "machine": machine(),
    }), flush=True)
    sys.exit(proc.returncode)


if __name__ == "__main__":
    main()
