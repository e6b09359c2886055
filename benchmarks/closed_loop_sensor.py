"""Closed loop under ideal and D435 sensing, side by side, on one draw.

    PYTHONPATH=$PWD python benchmarks/closed_loop_sensor.py --eval-seed 7 --report /tmp/sensing-7 \
        [--methods affordance-gt,box-center-gt] [--scenes 1-6] [--tasks 20] [--workers 2] [--bundle DIR]

Without --eval-seed it runs the six paper scenes. --bundle is the iganet methods' bundle.

Runs `iga eval sim --sensor ideal,d435` once (every method under both conditions, one report.md
with the side-by-side table) and prints one JSON line: per condition and method the success
rate, all tasks and grasps, and the condition's throughput (its tasks over its jobs' summed
seconds, divided by the workers: the two conditions share the pool), with the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from robot_scoreboard import summarise  # the one tally of a two-sensor report (this folder is on sys.path)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--eval-seed", type=int, default=None, help="a development draw; omitted: the paper scenes")
    ap.add_argument("--report", required=True)
    ap.add_argument("--methods", default="affordance-gt,box-center-gt")
    ap.add_argument("--scenes", default="1-6")
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--bundle", default=None, help="the bundle of the iganet methods")
    a = ap.parse_args()
    load0 = os.getloadavg()
    t0 = time.time()
    cmd = [sys.executable, "-m", "iga_jax.cli", "eval", "sim", "--methods", a.methods, "--scenes", a.scenes, "--tasks", str(a.tasks),
           "--workers", str(a.workers), "--sensor", "ideal,d435", "--report", a.report]
    cmd += ["--eval-seed", str(a.eval_seed)] if a.eval_seed is not None else []
    cmd += ["--bundle", a.bundle] if a.bundle else []
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        print(r.stderr[-2000:], file=sys.stderr)
        return r.returncode
    res = json.loads(Path(a.report, "results.json").read_text())
    jobs = [json.loads(p.read_text()) for p in Path(a.report, "jobs").glob("*.json")]
    out = {"command": " ".join(cmd[1:]), "wall_s": round(time.time() - t0, 1), "loadavg_before": [round(x, 2) for x in load0],
           "loadavg_after": [round(x, 2) for x in os.getloadavg()], "tasks_per_s_all": res.get("tasks_per_s"), "conditions": {}}
    for s, cond in summarise(res, jobs, a.workers).items():
        tps = cond["tasks_per_s"]
        row = {"tasks_per_s": round(tps, 3) if tps == tps else None}
        for m, v in cond["methods"].items():
            row[m] = {k: f"{v[k][0]}/{v[k][1]}" for k in ("all", "grasp", "non_body")} | {"protective_stops": v["protective_stops"]}
        out["conditions"][s] = row
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
