"""The closed-loop figures to quote: the paper scenes and the report draws of the commit measured.

    .venv/bin/python benchmarks/closed_loop_report.py --bundles seed0=B0,seed1=B1 --noaug-bundles seed0=N0,seed1=N1 \
        --out DIR [--draws 3] [--tasks 20] [--workers 2] [--commit HASH] [--size 640x480]

Report draws are `iga_jax.closedloop.draws.report_draws(commit)`: a pure function of the commit,
never a development draw (docs/EVAL.md "Development draws and report draws"). Without --commit the
commit is the checkout's HEAD, and a tree with uncommitted changes to tracked files is refused:
its figures would not be the commit's.

Per draw (the paper scenes, then each report draw): the six scenes are written once with `iga data
synth --eval-scenes [--eval-seed S]`, then `iga eval sim --eval-data` runs iganet and iganet-noaug
once per training seed (one report folder each: a report folder's jobs resume, and another bundle
must not resume them) and box-center-gt and affordance-gt once (they do not read a bundle). Each
`iga eval sim` report stays in DIR/<draw>/<seed or gt>/.

Prints, and writes as DIR/report.md and DIR/report.json: per draw and method the success over all
tasks, the seen scenes (1-3), the unseen scenes (4-6), per instructed part and per intent (from
the scenes' task lists); iganet's rows are the mean over training seeds with the seeds' values.
Then the mean over the report draws with its spread (standard deviation over draws; for the
iganet methods also over draws x seeds). The paper scenes never enter the mean: they are
development scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LEARNED = ("iganet", "iganet-noaug")
GT = ("box-center-gt", "affordance-gt")
METHODS = (*LEARNED, *GT)
SEEN = (1, 2, 3)


def parse_bundles(s: str, flag: str) -> dict[str, str]:
    """'seed0=PATH,seed1=PATH' -> {name: path}; every path must be a bundle."""
    out: dict[str, str] = {}
    for item in (x.strip() for x in s.split(",") if x.strip()):
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"{flag}: expected NAME=PATH[,NAME=PATH...], found {item!r}")
        if name in out:
            raise SystemExit(f"{flag}: training seed {name!r} given twice")
        if not (Path(path) / "model_card.json").is_file():
            raise SystemExit(f"{flag}: {name}={path}: no model_card.json (a bundle from 'iga export' is expected)")
        out[name] = path
    return out


def draw_key(eval_seed: int | None) -> str:
    return "paper" if eval_seed is None else f"draw{eval_seed}"


def _iga(*args: str, log: Path) -> None:
    cmd = [sys.executable, "-m", "iga_jax.cli", *args]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        f.write(f"$ iga {' '.join(args)}\n{r.stdout}{r.stderr}rc {r.returncode}, {time.perf_counter() - t0:.1f} s\n")
    if r.returncode != 0:
        tail = (r.stderr.strip() or r.stdout.strip()).splitlines()[-1:] or ["(no output)"]
        raise SystemExit(f"iga {' '.join(args[:3])} ... failed (rc {r.returncode}): {tail[0]} (log: {log})")


def task_meta(eval_data: Path) -> dict[tuple[int, str], dict]:
    """(scene, task id) -> the task's part and intent, from the scenes' scene.json."""
    out = {}
    for k in range(1, 7):
        sc = json.loads((eval_data / "scenes" / f"eval-{k}" / "scene.json").read_text())
        for t in sc["tasks"]:
            out[(k, t["id"])] = {"part": t["part"], "intent": t["intent"]}
    return out


def rates(results: list[dict], method: str, meta: dict) -> dict[str, dict[str, list[int]]]:
    """{group: {key: [successes, tasks]}} for one method's tasks of one report."""
    g: dict[str, dict[str, list[int]]] = {"split": {}, "part": {}, "intent": {}}
    for r in results:
        if r["method"] != method:
            continue
        m = meta[(r["scene"], r["task_id"])]
        keys = {"split": ["all", "seen" if r["scene"] in SEEN else "unseen"], "part": [m["part"]], "intent": [m["intent"]]}
        for group, ks in keys.items():
            for k in ks:
                c = g[group].setdefault(k, [0, 0])
                c[0] += int(bool(r["success"]))
                c[1] += 1
    return g


def run_draw(eval_seed: int | None, a: argparse.Namespace, bundles: dict[str, str], noaug: dict[str, str]) -> dict:
    """Every method on one draw; {method: {run name: counts}} plus the draw's name."""
    d = Path(a.out) / draw_key(eval_seed)
    data = d / "scenes"
    log = Path(a.out) / "commands.log"
    seed_args = [] if eval_seed is None else ["--eval-seed", str(eval_seed)]
    _iga("data", "synth", "--eval-scenes", *seed_args, "--out", str(data), "--size", a.size, "--tasks", str(max(a.tasks, 1)),
         "--workers", str(a.workers), log=log)
    meta = task_meta(data)
    common = ["--eval-data", str(data), *seed_args, "--scenes", a.scenes, "--tasks", str(a.tasks), "--workers", str(a.workers), "--seed", "0"]
    out: dict[str, dict[str, dict]] = {m: {} for m in METHODS}
    for name in bundles:
        rep = d / name
        _iga("eval", "sim", "--bundle", bundles[name], "--bundle-noaug", noaug[name], "--methods", ",".join(LEARNED), "--report", str(rep), *common, log=log)
        res = json.loads((rep / "results.json").read_text())
        for m in LEARNED:
            out[m][name] = rates(res["results"], m, meta)
    rep = d / "gt"
    _iga("eval", "sim", "--methods", ",".join(GT), "--report", str(rep), *common, log=log)
    res = json.loads((rep / "results.json").read_text())
    for m in GT:
        out[m]["gt"] = rates(res["results"], m, meta)
    return {"eval_seed": eval_seed, "key": draw_key(eval_seed), "runs": out}


def frac(c: list[int] | None) -> float | None:
    return None if not c or c[1] == 0 else c[0] / c[1]


def draw_value(draw: dict, method: str, group: str, key: str) -> tuple[float | None, list[float]]:
    """(mean over the method's runs of this draw, each run's value)."""
    vals = [v for v in (frac(run[group].get(key)) for run in draw["runs"][method].values()) if v is not None]
    return (statistics.fmean(vals) if vals else None), vals


def summarise(draws: list[dict]) -> dict:
    """Mean and spread over the report draws (the paper scenes excluded), per method, group and key."""
    report = [d for d in draws if d["eval_seed"] is not None]
    out: dict = {}
    for m in METHODS:
        for group in ("split", "part", "intent"):
            keys = sorted({k for d in report for run in d["runs"][m].values() for k in run[group]})
            for k in keys:
                per_draw = [v for v in (draw_value(d, m, group, k)[0] for d in report) if v is not None]
                per_run = [v for d in report for v in draw_value(d, m, group, k)[1]]
                out.setdefault(m, {}).setdefault(group, {})[k] = {
                    "mean": statistics.fmean(per_draw) if per_draw else None,
                    "sd_draws": statistics.stdev(per_draw) if len(per_draw) > 1 else None,
                    "sd_runs": statistics.stdev(per_run) if len(per_run) > 1 else None,
                    "min": min(per_draw) if per_draw else None, "max": max(per_draw) if per_draw else None,
                    "draws": len(per_draw), "runs": len(per_run),
                    "tasks": sum(c[1] for d in report for run in d["runs"][m].values() for c in [run[group].get(k, [0, 0])]),
                }
    return out


def pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f}%"


def draw_cell(draw: dict, m: str, group: str, key: str) -> str:
    mean, vals = draw_value(draw, m, group, key)
    if mean is None:
        return "–"
    n = sum(run[group].get(key, [0, 0])[1] for run in draw["runs"][m].values()) // max(1, len(draw["runs"][m]))
    seeds = f" ({' / '.join(f'{100 * v:.0f}' for v in vals)})" if len(vals) > 1 else ""
    return f"{pct(mean)} of {n}{seeds}"


def mean_cell(s: dict | None) -> str:
    if not s or s["mean"] is None:
        return "–"
    sd = "" if s["sd_draws"] is None else f" ± {100 * s['sd_draws']:.1f}"
    runs = "" if s["sd_runs"] is None or s["runs"] == s["draws"] else f" (runs ± {100 * s['sd_runs']:.1f})"
    return f"{pct(s['mean'])}{sd}{runs} [{100 * s['min']:.0f}–{100 * s['max']:.0f}]"


HEADLINES = (  # the targets, per draw: (column, function of the draw's mean rates)
    ("iganet − box-center-gt, all", lambda r: r["iganet", "all"] - r["box-center-gt", "all"]),
    ("iganet − box-center-gt, unseen", lambda r: r["iganet", "unseen"] - r["box-center-gt", "unseen"]),
    ("iganet / affordance-gt, all", lambda r: r["iganet", "all"] / r["affordance-gt", "all"] if r["affordance-gt", "all"] else None),
    ("iganet − iganet-noaug, unseen", lambda r: r["iganet", "unseen"] - r["iganet-noaug", "unseen"]),
)


def headlines(draws: list[dict]) -> dict:
    """Per draw key, the headline numbers (differences in points, the ratio as a fraction), and their
    mean and standard deviation over the report draws."""
    out: dict = {"draws": {}, "mean": {}, "sd": {}}
    for d in draws:
        r = {(m, k): draw_value(d, m, "split", k)[0] for m in METHODS for k in ("all", "unseen")}
        if any(v is None for v in r.values()):
            continue
        out["draws"][d["key"]] = {name: f(r) for name, f in HEADLINES}
    report = [v for k, v in out["draws"].items() if k != "paper"]
    for name, _ in HEADLINES:
        vals = [v[name] for v in report if v[name] is not None]
        out["mean"][name] = statistics.fmean(vals) if vals else None
        out["sd"][name] = statistics.stdev(vals) if len(vals) > 1 else None
    return out


def _fmt(name: str, v: float | None, sd: float | None = None) -> str:
    if v is None:
        return "–"
    unit = (lambda x: f"{100 * x:.0f}%") if "/" in name else (lambda x: f"{100 * x:+.1f} pts")
    return unit(v) + ("" if sd is None else f" ± {100 * sd:.1f}")


def markdown(draws: list[dict], summary: dict, meta: dict) -> str:
    L = [f"# Closed loop on the report draws of {meta['commit'][:12]}", "",
         f"Report draws `--eval-seed` {', '.join(str(d['eval_seed']) for d in draws if d['eval_seed'] is not None)} "
         f"(`report_draws(commit)`, closedloop/draws.py), {meta['tasks']} tasks per scene, training seeds {', '.join(meta['seeds'])}; "
         "the paper scenes are development scenes and stay out of the mean. A draw's cell: success rate of that many tasks, "
         "for iganet the mean over training seeds (each seed's in brackets). The mean: over report draws ± the standard "
         "deviation over draws (runs ±: over draws x seeds) [lowest–highest draw].", ""]
    h = meta["headlines"]
    names = [n for n, _ in HEADLINES]
    L += ["## Headline (iganet: mean over training seeds)", "", "| draw | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for key, v in h["draws"].items():
        L.append(f"| {key} | " + " | ".join(_fmt(n, v[n]) for n in names) + " |")
    L += ["| **mean of report draws** | " + " | ".join(_fmt(n, h["mean"][n], h["sd"][n]) for n in names) + " |", ""]
    groups = [("split", "all, seen (scenes 1-3), unseen (4-6)"), ("part", "per instructed part"), ("intent", "per intent")]
    for group, title in groups:
        keys = sorted({k for d in draws for m in METHODS for run in d["runs"][m].values() for k in run[group]},
                      key=lambda k: ({"all": 0, "seen": 1, "unseen": 2}.get(k, 3), k == "body", k))
        L += [f"## {title}", ""]
        for k in keys:
            L += [f"**{k}**", "", "| draw | " + " | ".join(METHODS) + " | iganet − box-center-gt |", "|---" * (len(METHODS) + 2) + "|"]
            for d in draws:
                a, b = draw_value(d, "iganet", group, k)[0], draw_value(d, "box-center-gt", group, k)[0]
                gap = "–" if a is None or b is None else f"{100 * (a - b):+.1f} pts"
                L.append(f"| {d['key']} | " + " | ".join(draw_cell(d, m, group, k) for m in METHODS) + f" | {gap} |")
            s = {m: summary.get(m, {}).get(group, {}).get(k) for m in METHODS}
            gap = "–"
            if s["iganet"] and s["box-center-gt"] and s["iganet"]["mean"] is not None and s["box-center-gt"]["mean"] is not None:
                gap = f"{100 * (s['iganet']['mean'] - s['box-center-gt']['mean']):+.1f} pts"
            L += ["| **mean of report draws** | " + " | ".join(mean_cell(s[m]) for m in METHODS) + f" | {gap} |", ""]
    L += [f"Commands: DIR/commands.log. Wall time {meta['wall_s']:.0f} s, load average before/after {meta['load_before']} / {meta['load_after']}."]
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="iganet, iganet-noaug, box-center-gt and affordance-gt on the paper scenes and the commit's report draws")
    ap.add_argument("--bundles", required=True, help="iganet bundles per training seed: seed0=PATH,seed1=PATH (two or more seeds)")
    ap.add_argument("--noaug-bundles", required=True, help="iganet-noaug bundles, the same seed names: seed0=PATH,seed1=PATH")
    ap.add_argument("--out", required=True, help="output folder: report.md, report.json, commands.log, each draw's scenes and iga eval sim reports")
    ap.add_argument("--draws", type=int, default=3, help="report draws (at least 3 for figures to quote)")
    ap.add_argument("--tasks", type=int, default=20, help="tasks per scene (20 for figures to quote)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes of each iga command")
    ap.add_argument("--size", default="640x480", help="render size of the scenes")
    ap.add_argument("--commit", default=None, help="the commit measured (default: HEAD; then uncommitted changes are refused)")
    ap.add_argument("--allow-one-seed", action="store_true", help="accept one training seed (checks only: the figures need two)")
    ap.add_argument("--scenes", default="1-6", help="evaluation scenes (all six for figures to quote; fewer for checks)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper scenes: they are development scenes and never enter the mean of the report draws, so the quoted figures stay complete (saves one draw's time)")
    a = ap.parse_args(argv)
    from iga_jax.closedloop import draws as draws_lib

    bundles, noaug = parse_bundles(a.bundles, "--bundles"), parse_bundles(a.noaug_bundles, "--noaug-bundles")
    if set(bundles) != set(noaug):
        raise SystemExit(f"--noaug-bundles: expected the seeds of --bundles ({', '.join(bundles)}), found {', '.join(noaug)}")
    if len(bundles) < 2 and not a.allow_one_seed:
        raise SystemExit(f"--bundles: expected at least 2 training seeds, found {len(bundles)} (--allow-one-seed for a check)")
    if a.commit is None:
        try:
            commit = draws_lib.head_commit()
        except RuntimeError as e:
            raise SystemExit(str(e)) from None
        if draws_lib.is_dirty():
            raise SystemExit("the working tree has uncommitted changes: commit them, or name the commit measured with --commit")
    else:
        commit = a.commit
    try:
        seeds = draws_lib.report_draws(commit, a.draws)
    except ValueError as e:
        raise SystemExit(f"--commit/--draws: {e}") from None
    print(f"commit {commit}: report draws --eval-seed {' '.join(map(str, seeds))}", flush=True)
    load0 = " ".join(f"{x:.1f}" for x in os.getloadavg())
    t0 = time.perf_counter()
    draws = []
    for s in ([] if a.no_paper else [None]) + seeds:
        d = run_draw(s, a, bundles, noaug)
        draws.append(d)
        print(f"{d['key']}: " + ", ".join(f"{m} {draw_cell(d, m, 'split', 'all')}" for m in METHODS), flush=True)
    summary = summarise(draws)
    meta = {"commit": commit, "report_draws": seeds, "tasks": a.tasks, "scenes": a.scenes, "seeds": list(bundles), "bundles": bundles, "noaug_bundles": noaug,
            "size": a.size, "wall_s": time.perf_counter() - t0, "load_before": load0, "load_after": " ".join(f"{x:.1f}" for x in os.getloadavg())}
    meta["headlines"] = headlines(draws)
    md = markdown(draws, summary, meta)
    from iga_jax import io

    out = Path(a.out)
    io.atomic_write_text(out / "report.md", md)
    io.atomic_write_json(out / "report.json", {"format": "iga-closed-loop-report", "version": 1, **meta, "draws": draws, "mean_of_report_draws": summary})
    print(md)
    print(f"closed_loop_report: {out / 'report.md'}, {out / 'report.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
