"""What `iga eval sim --rerun FILE.rrd` costs: the recording's size and the run's wall time with and without it.

    python benchmarks/rerun_overhead.py --scenes 1-6 --tasks 20 --methods affordance-gt --rounds 2 --out /tmp/rerun_bench

The same evaluation runs without and with --rerun, alternating in ABBA order (round 0: without, with;
round 1: with, without; ...) so that a drift in the machine's load falls on both alike. Each run is a
fresh `iga eval sim` process with its own report folder (nothing resumed). Prints, per run, the wall
time of the process, the evaluation's own wall_s (results.json), the CPU seconds of the process and
its workers, the recording's size, the load average; then the ratios of the medians (wall and CPU),
and writes it all to OUT/rerun_overhead.json. On a shared machine the CPU ratio is the steadier one.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_once(out: Path, tag: str, args: argparse.Namespace, record: bool) -> dict:
    rep = out / tag
    cmd = [sys.executable, "-m", "iga_jax.cli", "eval", "sim", "--scenes", args.scenes, "--tasks", str(args.tasks), "--methods", args.methods,
           "--workers", str(args.workers), "--size", args.size, "--report", str(rep), "--overwrite"]
    rrd = out / f"{tag}.rrd"
    if record:
        cmd += ["--rerun", str(rrd)]
    load0 = os.getloadavg()
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # CPU seconds of the run and its workers (waited-for descendants): what the run itself spent,
    # much less swayed than the wall time by other processes on a shared machine.
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    if r.returncode != 0:
        sys.exit(f"rerun_overhead: {' '.join(cmd)} failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    res = json.loads((rep / "results.json").read_text())
    return {"tag": tag, "rerun": record, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "eval_wall_s": res["wall_s"], "tasks": len(res["results"]),
            "resumed": res["resumed_tasks"], "rrd_bytes": rrd.stat().st_size if record else None,
            "load_before": [round(x, 2) for x in load0], "load_after": [round(x, 2) for x in os.getloadavg()]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", default="1-6")
    p.add_argument("--tasks", type=int, default=20)
    p.add_argument("--methods", default="affordance-gt")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--size", default="640x480")
    p.add_argument("--rounds", type=int, default=2, help="rounds of one run without and one with --rerun (ABBA order)")
    p.add_argument("--out", required=True, help="folder for the reports, the recordings and rerun_overhead.json")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    for i in range(args.rounds):
        for record in ((False, True) if i % 2 == 0 else (True, False)):
            run = run_once(out, f"r{i}-{'with' if record else 'without'}", args, record)
            runs.append(run)
            size = f", {run['rrd_bytes'] / 1e6:.1f} MB" if record else ""
            print(f"{run['tag']:<12} {run['wall_s']:7.1f} s (eval {run['eval_wall_s']:.1f} s, CPU {run['cpu_s']:.1f} s), {run['tasks']} tasks{size}, "
                  f"load {run['load_before'][0]:.1f} -> {run['load_after'][0]:.1f}", flush=True)
    with_ = [r["wall_s"] for r in runs if r["rerun"]]
    without = [r["wall_s"] for r in runs if not r["rerun"]]
    ratio = statistics.median(with_) / statistics.median(without)
    pairs = [runs[k + 1]["wall_s"] / runs[k]["wall_s"] if runs[k + 1]["rerun"] else runs[k]["wall_s"] / runs[k + 1]["wall_s"]
             for k in range(0, len(runs), 2)]
    sizes = [r["rrd_bytes"] for r in runs if r["rerun"]]
    cpu_ratio = statistics.median(r["cpu_s"] for r in runs if r["rerun"]) / statistics.median(r["cpu_s"] for r in runs if not r["rerun"])
    summary = {"command": " ".join(sys.argv), "args": vars(args), "runs": runs, "median_ratio": round(ratio, 4), "median_cpu_ratio": round(cpu_ratio, 4),
               "round_ratios": [round(x, 4) for x in pairs], "rrd_mb_max": round(max(sizes) / 1e6, 2), "cpus": os.cpu_count()}
    (out / "rerun_overhead.json").write_text(json.dumps(summary, indent=1))
    print(f"with/without --rerun: median wall ratio {ratio:.3f} (per round: {', '.join(f'{x:.3f}' for x in pairs)}), CPU ratio {cpu_ratio:.3f}; "
          f"recording {max(sizes) / 1e6:.1f} MB for {runs[0]['tasks']} tasks")
    return 0


if __name__ == "__main__":
    sys.exit(main())
