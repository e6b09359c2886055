"""The grasp and push geometry in closed loop: ground-truth affordance maps against box centres,
the map grasp rule against the paper's, on the six paper scenes and on fresh draws.

    .venv/bin/python benchmarks/closed_loop_geometry.py --draws paper,1,2,3 --rules map,paper \
        --methods affordance-gt,box-center-gt --workers 2 --out /tmp/geom

Each (draw, rule) runs `iga eval sim`'s evaluate() into OUT/<draw>-<rule>/ (results.json and
report.md, resumable), then prints one JSON line per (draw, rule, method): success over all tasks,
grasps, pushes, and tasks whose instructed part is not the body; tasks/s of that run (scene
generation included only for the first run of a draw); and the load average before and after, because
the machine is shared.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


from _timing import load_average  # noqa: E402  (this script's folder is on sys.path)


def rates(results: list[dict], method: str) -> dict:
    rs = [r for r in results if r["method"] == method]

    def cell(sel):
        return {"k": sum(bool(r["success"]) for r in sel), "n": len(sel)}

    return {"all": cell(rs), "grasp": cell([r for r in rs if r["action"] == "grasp"]), "push": cell([r for r in rs if r["action"] == "push"]),
            "not_body": cell([r for r in rs if r["part"] != "body"])}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--draws", default="paper,1,2,3", help="'paper' (the six fixed scenes) and/or --eval-seed values")
    ap.add_argument("--rules", default="map,paper", help="grasp rules (iga_jax.deploy.controller.GRASP_RULES)")
    ap.add_argument("--methods", default="affordance-gt,box-center-gt")
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from iga_jax.closedloop import run as cl
    from iga_jax.closedloop.execute import Criteria
    from iga_jax.gripper import Gripper

    for draw in a.draws.split(","):
        eval_seed = None if draw == "paper" else int(draw)
        for rule in a.rules.split(","):
            out = Path(a.out) / f"{draw}-{rule}"
            kw = {"bundle": None, "bundle_noaug": None, "owl": None, "threads": 1, "grasp_rule": rule, "gripper": Gripper().to_dict()}
            spec = cl.EvalSpec(a.methods.split(","), [1, 2, 3, 4, 5, 6], a.tasks, 0, a.workers, out, kw, dataclasses.asdict(Criteria()),
                               eval_seed=eval_seed)
            before = load_average()
            t0 = time.perf_counter()
            res = cl.evaluate(spec, progress=False)
            wall = time.perf_counter() - t0
            from iga_jax.closedloop.report import write_report

            write_report(res, out)
            for m in spec.methods:
                print(json.dumps({"draw": draw, "rule": rule, "method": m, **rates(res["results"], m), "tasks_per_s": res["tasks_per_s"],
                                  "wall_s": round(wall, 1), "workers": a.workers, "loadavg_before": before, "loadavg_after": load_average()}), flush=True)


if __name__ == "__main__":
    main()
