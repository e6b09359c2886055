"""The robot scoreboard's targets on a commit's report draws, under ideal and D435 sensing.

    PYTHONPATH=$PWD python benchmarks/robot_scoreboard.py --bundle demo_out/bundle_aug --out /tmp/scoreboard \
        [--commit HASH] [--draws 3] [--methods iganet,box-center-gt,affordance-gt] [--tasks 20] [--workers 2]

For each report draw of the commit (closedloop/draws.py: seeds nobody picked) it runs one
`iga eval sim --sensor ideal,d435` over the six scenes, then prints a markdown table per draw and
checks the targets of docs/EVAL.md "What the scoreboard promises" (per draw, then pooled):

- affordance-gt >= 90% of all tasks and >= 85% of its grasps on every draw, ideal sensing;
- affordance-gt >= 85% under D435; IGANet loses <= 5 points against ideal;
- affordance-gt - box-center-gt >= 25 points on the tasks whose part is not the body;
- >= 2 tasks/s on 2 workers in each condition (the condition's tasks over its jobs' summed
  seconds divided by the workers, since both conditions share one pool).

A draw that is already finished in OUT/draw-SEED resumes (iga eval sim's own resume), so an
interrupted run goes on where it stopped. The figures are only of the commit when the tree is
clean: the script says so when it is not.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from iga_jax.closedloop import draws  # noqa: E402


def _tally(rows: list[dict]) -> tuple[int, int]:
    return sum(bool(t["success"]) for t in rows), len(rows)


def _pct(k: int, n: int) -> float:
    return 100.0 * k / n if n else float("nan")


def summarise(res: dict, jobs: list[dict], workers: int) -> dict:
    """Per sensor condition and method: all, grasps, non-body tallies, protective stops; and tasks/s."""
    out: dict = {}
    for s in res["sensors"]:
        rs = [t for t in res["results"] if t.get("sensor", "ideal") == s]
        secs = sum(j["wall_s"] for j in jobs if j.get("sensor", "ideal") == s)
        cond: dict = {"tasks_per_s": len(rs) / (secs / workers) if secs else float("nan"), "methods": {}}
        for m in res["methods"]:
            mr = [t for t in rs if t["method"] == m]
            cond["methods"][m] = {
                "all": _tally(mr),
                "grasp": _tally([t for t in mr if t["action"] == "grasp"]),
                "non_body": _tally([t for t in mr if t["part"] != "body"]),
                "protective_stops": sum(1 for t in mr if str(t.get("reason", "")).startswith("protective stop")),
            }
        out[s] = cond
    return out


def checks(summary: dict) -> list[tuple[str, bool, str]]:
    """The targets on one draw: (name, met, the figure)."""
    ideal, d435 = summary.get("ideal"), summary.get("d435")
    out = []
    if ideal and "affordance-gt" in ideal["methods"]:
        a = ideal["methods"]["affordance-gt"]
        out.append(("ceiling >= 90% (ideal)", _pct(*a["all"]) >= 90.0, f"{a['all'][0]}/{a['all'][1]} ({_pct(*a['all']):.1f}%)"))
        out.append(("ceiling grasps >= 85% (ideal)", _pct(*a["grasp"]) >= 85.0, f"{a['grasp'][0]}/{a['grasp'][1]} ({_pct(*a['grasp']):.1f}%)"))
        if "box-center-gt" in ideal["methods"]:
            b = ideal["methods"]["box-center-gt"]
            gap = _pct(*a["non_body"]) - _pct(*b["non_body"])
            out.append(("non-body gap >= 25 pts (ideal)", gap >= 25.0, f"{gap:+.1f} pts"))
    if d435 and "affordance-gt" in d435["methods"]:
        a = d435["methods"]["affordance-gt"]
        out.append(("ceiling >= 85% (d435)", _pct(*a["all"]) >= 85.0, f"{a['all'][0]}/{a['all'][1]} ({_pct(*a['all']):.1f}%)"))
    if ideal and d435 and "iganet" in ideal["methods"]:
        loss = _pct(*ideal["methods"]["iganet"]["all"]) - _pct(*d435["methods"]["iganet"]["all"])
        out.append(("IGANet loses <= 5 pts (d435)", loss <= 5.0, f"{loss:+.1f} pts"))
    for s, cond in summary.items():
        out.append((f">= 2 tasks/s ({s})", cond["tasks_per_s"] >= 2.0, f"{cond['tasks_per_s']:.2f}"))
    return out


def table(title: str, summary: dict) -> str:
    lines = [f"### {title}", "", "| sensor | method | all | grasps | non-body | protective stops |", "|---|---|---|---|---|---|"]
    for s, cond in summary.items():
        for m, v in cond["methods"].items():
            cells = [f"{k}/{n} ({_pct(k, n):.1f}%)" for k, n in (v["all"], v["grasp"], v["non_body"])]
            lines.append(f"| {s} | {m} | " + " | ".join(cells) + f" | {v['protective_stops']} |")
    lines += ["", "| target | met | figure |", "|---|---|---|"]
    lines += [f"| {name} | {'yes' if ok else '**no**'} | {fig} |" for name, ok, fig in checks(summary)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", required=True, help="bundle directory (from 'iga export') for the method iganet")
    ap.add_argument("--out", required=True, help="folder: one iga eval sim report per draw (draw-SEED/) and scoreboard.md")
    ap.add_argument("--commit", default=None, help="commit whose report draws are run (default: HEAD of this checkout)")
    ap.add_argument("--draws", type=int, default=draws.N_REPORT_DRAWS, help="how many report draws")
    ap.add_argument("--methods", default="iganet,box-center-gt,affordance-gt", help="methods, comma-separated")
    ap.add_argument("--scenes", default="1-6", help="evaluation scenes")
    ap.add_argument("--tasks", type=int, default=20, help="tasks per scene")
    ap.add_argument("--workers", type=int, default=2, help="worker processes of iga eval sim")
    a = ap.parse_args(argv)
    try:
        commit = a.commit or draws.head_commit(ROOT)
        seeds = draws.report_draws(commit, a.draws)
    except (ValueError, RuntimeError) as e:
        print(f"robot_scoreboard: error: {e}", file=sys.stderr)
        return 2
    if not Path(a.bundle, "model_card.json").is_file():
        print(f"robot_scoreboard: error: --bundle {a.bundle}: expected a bundle folder with model_card.json, found none", file=sys.stderr)
        return 2
    dirty = a.commit is None and draws.is_dirty(ROOT)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    parts = [f"# Robot scoreboard on the report draws of {commit}", "",
             f"bundle {a.bundle}; {a.tasks} tasks x scenes {a.scenes}; {a.workers} workers; machine {os.cpu_count()} cores"
             + ("; **the tree differs from the commit**" if dirty else ""), ""]
    met_all = True
    pooled_res: dict = {"results": []}
    pooled_jobs: list[dict] = []
    for seed in seeds:
        rep = out / f"draw-{seed}"
        load0, t0 = os.getloadavg(), time.time()
        cmd = [sys.executable, "-m", "iga_jax.cli", "eval", "sim", "--bundle", a.bundle, "--methods", a.methods, "--scenes", a.scenes,
               "--tasks", str(a.tasks), "--workers", str(a.workers), "--eval-seed", str(seed), "--sensor", "ideal,d435", "--report", str(rep)]
        print(f"robot_scoreboard: draw {seed}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        r = subprocess.run(cmd, cwd=ROOT)
        if r.returncode:
            print(f"robot_scoreboard: error: iga eval sim on draw {seed} exited {r.returncode} (report folder {rep})", file=sys.stderr)
            return r.returncode
        res = json.loads((rep / "results.json").read_text())
        jobs = [json.loads(p.read_text()) for p in (rep / "jobs").glob("*.json")]
        summary = summarise(res, jobs, a.workers)
        pooled_res.update(sensors=res["sensors"], methods=res["methods"])
        pooled_res["results"] += res["results"]
        pooled_jobs += jobs
        met_all &= all(ok for _, ok, _ in checks(summary))
        parts += [table(f"report draw {seed}", summary), "",
                  f"wall {time.time() - t0:.0f} s; load average {load0[0]:.2f} before, {os.getloadavg()[0]:.2f} after", ""]
    # The draws pooled: what a target on "the report draws" (not "every draw") is read against.
    parts += [table(f"the {len(seeds)} report draws pooled", summarise(pooled_res, pooled_jobs, a.workers)), ""]
    parts.append(f"All targets met on every draw: {'yes' if met_all else '**no**'}")
    text = "\n".join(parts) + "\n"
    tmp = out / "scoreboard.md.tmp"
    tmp.write_text(text)
    tmp.replace(out / "scoreboard.md")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
