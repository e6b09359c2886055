"""Closed-loop throughput: tasks per second of `iga eval sim` with 1 and 2 workers, side by side.

    .venv/bin/python benchmarks/closed_loop.py [--method box-center-gt] [--bundle B] [--scenes 1,4] [--tasks 10]

Each configuration runs the same (method, scene, task) jobs from scratch into a temporary report
(scene generation excluded: the scenes are generated once, before timing). Prints tasks/s and the
median per-task time split into reload+render, method (controller) and execution (physics).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="box-center-gt")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--scenes", default="1,4")
    ap.add_argument("--tasks", type=int, default=10)
    ap.add_argument("--workers", default="1,2")
    a = ap.parse_args()
    import dataclasses

    from closedloop import run as cl
    from data.sim.execute import Criteria

    scenes = [int(s) for s in a.scenes.split(",")]
    kw = {"bundle": a.bundle, "bundle_noaug": None, "owl": None, "threads": 1}
    spec0 = cl.EvalSpec([a.method], scenes, a.tasks, 0, 1, Path("."), kw, dataclasses.asdict(Criteria()))
    loaded = cl.load_scenes(spec0)
    cl.load_scenes = lambda spec: loaded  # time the loop, not scene generation
    out = {}
    for w in (int(x) for x in a.workers.split(",")):
        d = Path(tempfile.mkdtemp(prefix="iga-cl-bench-"))
        spec = dataclasses.replace(spec0, workers=w, report=d)
        t0 = time.perf_counter()
        res = cl.evaluate(spec, progress=False)
        wall = time.perf_counter() - t0
        ts = res["results"]
        med = {k: round(statistics.median(t["timings_s"][k] for t in ts), 3) for k in ("reload_render", "method", "execute", "total")}
        out[f"workers={w}"] = {"tasks": len(ts), "wall_s": round(wall, 2), "tasks_per_s": round(len(ts) / wall, 3), "median_task_s": med,
                               "successes": sum(t["success"] for t in ts)}
        shutil.rmtree(d)
    print(json.dumps({"method": a.method, "scenes": scenes, "tasks_per_scene": a.tasks, **out}, indent=2))


if __name__ == "__main__":
    main()
