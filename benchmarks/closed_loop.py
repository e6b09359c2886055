"""Closed-loop throughput: tasks per second of `iga eval sim` with 1 and 2 workers, side by side.

    .venv/bin/python benchmarks/closed_loop.py [--method box-center-gt] [--bundle B] [--scenes 1,4] [--tasks 10]
    .venv/bin/python benchmarks/closed_loop.py --method box-center-owl,box-center-gt --scenes 1 --tasks 10 --workers 1 [--owl DIR]

--method takes a comma list: the methods run one after another on the same scenes and tasks, so
their per-stage medians compare side by side. box-center-owl's detector is resolved as `iga eval
sim` resolves it (--owl, else the bundle's vision encoder, else config demo's owlvit-random:demo).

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

from _timing import load_average, machine  # noqa: E402  (this script's folder is on sys.path)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--method", default="box-center-gt")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--scenes", default="1,4")
    ap.add_argument("--tasks", type=int, default=10)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--owl", default=None, help="box-center-owl's detector (default: as iga eval sim resolves it)")
    a = ap.parse_args()
    import dataclasses

    from iga_jax.closedloop import run as cl
    from iga_jax.closedloop.execute import Criteria

    scenes = [int(s) for s in a.scenes.split(",")]
    methods = [m.strip() for m in a.method.split(",") if m.strip()]
    kw = {"bundle": a.bundle, "bundle_noaug": None, "owl": a.owl, "threads": 1}
    if "box-center-owl" in methods:
        from iga_jax.closedloop import owl

        src = owl.resolve_source(a.owl, a.bundle)
        owl.ensure_processor(src)
        kw.update(owl=src.model, owl_origin=src.origin, owl_random_weights=src.random_weights)
    spec0 = cl.EvalSpec(methods[:1], scenes, a.tasks, 0, 1, Path("."), kw, dataclasses.asdict(Criteria()))
    loaded = cl.load_scenes(spec0)
    cl.load_scenes = lambda spec: loaded  # time the loop, not scene generation
    report = {"scenes": scenes, "tasks_per_scene": a.tasks, "render": list(spec0.size),
              "owl": {k: kw[k] for k in ("owl", "owl_origin", "owl_random_weights")} if "owl_origin" in kw else None,
              "machine": machine(), "load_before": load_average()}
    for m in methods:
        out = {}
        for w in (int(x) for x in a.workers.split(",")):
            d = Path(tempfile.mkdtemp(prefix="iga-cl-bench-"))
            spec = dataclasses.replace(spec0, methods=[m], workers=w, report=d)
            t0 = time.perf_counter()
            res = cl.evaluate(spec, progress=False)
            wall = time.perf_counter() - t0
            ts = res["results"]
            med = {k: round(statistics.median(t["timings_s"][k] for t in ts), 3) for k in ("reload_render", "method", "execute", "total")}
            out[f"workers={w}"] = {"tasks": len(ts), "wall_s": round(wall, 2), "tasks_per_s": round(len(ts) / wall, 3), "median_task_s": med,
                                   "method_s_min_max": [round(min(t["timings_s"]["method"] for t in ts), 3), round(max(t["timings_s"]["method"] for t in ts), 3)],
                                   "successes": sum(t["success"] for t in ts)}
            shutil.rmtree(d)
        report[m] = out
    report["load_after"] = load_average()
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
