"""The ceiling per draw: affordance-gt and box-center-gt over all tasks, grasps and non-body tasks,
and the ceiling's failures, from `iga eval sim` report folders.

    iga eval sim --methods affordance-gt,box-center-gt --scenes 1-6 --tasks 20 --workers 2 \
        [--eval-seed S] --report DIR
    python benchmarks/ceiling_table.py DIR [DIR ...]

Prints one markdown row per (report, method) and, per report, the failed tasks of affordance-gt
with their reasons (the failure classes of docs/EVAL.md "Where the ground-truth map still fails").
Reads DIR/results.json, or the finished (method, scene) jobs in DIR/jobs/ of a run still going.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def load(report: Path) -> tuple[str, list[dict]]:
    res = report / "results.json"
    if res.is_file():
        d = json.loads(res.read_text())
        return ("paper" if d.get("eval_seed") is None else str(d["eval_seed"])), d["results"]
    tasks, draw = [], "?"
    for f in sorted((report / "jobs").glob("*.json")):
        job = json.loads(f.read_text())
        draw = "paper" if job.get("eval_seed") is None else str(job["eval_seed"])
        tasks += [{**t, "method": job["method"]} for t in job["tasks"]]
    return draw, tasks


def cell(sel: list[dict]) -> str:
    k, n = sum(bool(t["success"]) for t in sel), len(sel)
    return f"{k}/{n} ({100 * k / n:.0f}%)" if n else "-"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("reports", nargs="+", type=Path, help="report folders of 'iga eval sim --report'")
    args = p.parse_args()
    print("| draw | method | all | grasps | pushes | non-body |\n|---|---|---|---|---|---|")
    fails = []
    for rep in args.reports:
        draw, tasks = load(rep)
        for m in ("affordance-gt", "box-center-gt"):
            ts = [t for t in tasks if t["method"] == m]
            if not ts:
                continue
            print(f"| {draw} | {m} | {cell(ts)} | {cell([t for t in ts if t['action'] == 'grasp'])} | "
                  f"{cell([t for t in ts if t['action'] == 'push'])} | {cell([t for t in ts if t['part'] != 'body'])} |")
            if m == "affordance-gt":
                fails += [(draw, t) for t in ts if not t["success"]]
    print()
    for draw, t in fails:
        print(f"- draw {draw} scene {t['scene']} {t['task_id']} {t['action']} {t['part']}: \"{t['instruction']}\": {t['reason']}")


if __name__ == "__main__":
    main()
