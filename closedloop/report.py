"""results.json -> report.md: the paper's table with Wilson intervals, a bar chart, image strips.

Drawing is OpenCV only (no plotting dependency): the chart and the strips are PNGs.

offline.json (train/offline.py, the format `iga eval --report` writes) adds its "Offline metrics"
section. `render(DIR)` rebuilds report.md from whichever of the two files are there.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import io
from iga_jax.errors import InputError
from iga_jax.train.offline import offline_section

SEEN, UNSEEN = (1, 2, 3), (4, 5, 6)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95% for z = 1.96); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def cell(k: int, n: int) -> str:
    if n == 0:
        return "–"
    lo, hi = wilson(k, n)
    return f"{k}/{n} ({100 * k / n:.0f}%) [{100 * lo:.0f}–{100 * hi:.0f}]"


def tally(results: list[dict]) -> dict[tuple[str, int], tuple[int, int]]:
    out: dict[tuple[str, int], list[int]] = {}
    for r in results:
        c = out.setdefault((r["method"], r["scene"]), [0, 0])
        c[0] += int(bool(r["success"]))
        c[1] += 1
    return {k: (v[0], v[1]) for k, v in out.items()}


def label(m: str, res: dict[str, Any]) -> str:
    """The method's row label; a random-weight OWL-ViT says so where the number is read."""
    from iga_jax.closedloop.methods import LABELS

    out = LABELS.get(m, m)
    if m == "box-center-owl" and res.get("method_options", {}).get("owl_random_weights"):
        out += " — RANDOM-WEIGHT detector, boxes are noise"
    return out


def owl_note(res: dict[str, Any]) -> str:
    """Where box-center-owl's boxes came from and how often the best box was below the threshold."""
    if "box-center-owl" not in res["methods"]:
        return ""
    o = res.get("method_options", {})
    rs = [r for r in res["results"] if r["method"] == "box-center-owl"]
    boxes = [r["method_info"]["box"] for r in rs if r.get("method_info", {}).get("box", {}).get("score") is not None]
    below = sum(1 for b in boxes if not b["above_threshold"])
    w = ("**random weights** (no pretrained OWL-ViT exists offline): its boxes say nothing about OWL-ViT, and neither does this row"
         if o.get("owl_random_weights") else "the weights given")
    return (f"box-center-owl: boxes from the OWL-ViT detection head of `{o.get('owl')}` ({o.get('owl_origin')}), {w}. "
            f"Query \"a photo of a <category>\" with the target's category; the best box is taken. "
            f"{len(boxes)} tasks queried the detector; in {below} of them even the best box scored below {o.get('owl_threshold')} "
            "and was taken anyway (results.json: method_info.box).\n")


def table(res: dict[str, Any]) -> str:
    t = tally(res["results"])
    scenes = res["scenes"]
    head = ["method"] + [f"scene {k}{' (seen)' if k in SEEN else ' (unseen)'}" for k in scenes] + ["seen mean", "unseen mean"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in res["methods"]:
        row = [f"{m}: {label(m, res)}"]
        for k in scenes:
            row.append(cell(*t.get((m, k), (0, 0))))
        for group in (SEEN, UNSEEN):
            ks = [t[(m, k)] for k in scenes if k in group and (m, k) in t]
            kk, nn = sum(a for a, _ in ks), sum(b for _, b in ks)
            row.append(cell(kk, nn))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def by_action(res: dict[str, Any]) -> str:
    lines = ["| method | grasp | push | refused or wrong primitive |", "|---|---|---|---|"]
    for m in res["methods"]:
        rs = [r for r in res["results"] if r["method"] == m]
        g = [r for r in rs if r["action"] == "grasp"]
        p = [r for r in rs if r["action"] == "push"]
        bad = sum(1 for r in rs if r["reason"].startswith(("refused", "planner chose")))
        lines.append(f"| {m} | {cell(sum(r['success'] for r in g), len(g))} | {cell(sum(r['success'] for r in p), len(p))} | {bad}/{len(rs)} |")
    return "\n".join(lines)


def by_part(res: dict[str, Any]) -> str:
    """Success per instructed part (handle, cap, rim, blades, body, ...) and method: a box-centre method
    should fail where the part is not at the box centre, an affordance method should not."""
    parts = sorted({r["part"] for r in res["results"]}, key=lambda p: (p == "body", p))
    lines = ["| method | " + " | ".join(parts) + " | all but body |", "|---" * (len(parts) + 2) + "|"]
    for m in res["methods"]:
        rs = [r for r in res["results"] if r["method"] == m]
        row = [m]
        for part in parts:
            ps = [r for r in rs if r["part"] == part]
            row.append(cell(sum(r["success"] for r in ps), len(ps)))
        nb = [r for r in rs if r["part"] != "body"]
        row.append(cell(sum(r["success"] for r in nb), len(nb)))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def ceiling_note(res: dict[str, Any]) -> str:
    """affordance-gt against the box-centre rows: how much a perfect map is worth through this controller."""
    if "affordance-gt" not in res["methods"]:
        return ""
    rs = res["results"]

    def rate(m, pred):
        sel = [r for r in rs if r["method"] == m and pred(r)]
        return (sum(r["success"] for r in sel), len(sel))

    out = ["**Ceiling:** `affordance-gt` acts on each task's ground-truth affordance map through the same planner, controller and "
           "executor: what a perfect affordance model would reach here."]
    for m in ("box-center-gt", "box-center-owl"):
        if m in res["methods"]:
            a, b = rate("affordance-gt", lambda r: r["part"] != "body"), rate(m, lambda r: r["part"] != "body")
            if a[1] and b[1]:
                out.append(f"On tasks whose instructed part is not the body: affordance-gt {cell(*a)}, {m} {cell(*b)} "
                           f"({100 * (a[0] / a[1] - b[0] / b[1]):+.0f} points).")
    return " ".join(out) + "\n"


def sensors_of(res: dict[str, Any]) -> list[str]:
    """The sensor conditions of a run (closedloop/sensor.py), in the order they were asked for."""
    return list(res.get("sensors") or ["ideal"])


def for_sensor(res: dict[str, Any], sensor: str) -> dict[str, Any]:
    """The run as if only `sensor` had been asked for (its tasks alone)."""
    return {**res, "results": [r for r in res["results"] if r.get("sensor", "ideal") == sensor], "sensors": [sensor]}


def sensor_table(res: dict[str, Any]) -> str:
    """Every method under every sensor condition, side by side: all tasks, grasps, pushes, and the
    change of the all-task rate against the first condition (points)."""
    conds = sensors_of(res)
    head = ["method"] + [f"{c}: {what}" for what in ("all", "grasp", "push") for c in conds] + [f"{c} vs {conds[0]}" for c in conds[1:]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in res["methods"]:
        rs = {c: [r for r in res["results"] if r["method"] == m and r.get("sensor", "ideal") == c] for c in conds}
        row = [m]
        for pred in (lambda r: True, lambda r: r["action"] == "grasp", lambda r: r["action"] == "push"):
            for c in conds:
                sel = [r for r in rs[c] if pred(r)]
                row.append(cell(sum(bool(r["success"]) for r in sel), len(sel)))
        rate = {c: sum(bool(r["success"]) for r in rs[c]) / len(rs[c]) if rs[c] else None for c in conds}
        for c in conds[1:]:
            row.append("–" if rate[c] is None or rate[conds[0]] is None else f"{100 * (rate[c] - rate[conds[0]]):+.0f}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def sensor_note(res: dict[str, Any]) -> str:
    from iga_jax.closedloop.sensor import SENSORS

    out = []
    for c in sensors_of(res):
        m = SENSORS.get(c)
        if m is None:
            out.append(f"`{c}`: the simulator's exact depth and camera calibration.")
        else:
            out.append(f"`{c}`: depth noise σ = z²·{m.subpixel}/({m.focal_px:.0f} px·{m.baseline_m * 1000:.0f} mm) "
                       f"({m.depth_sigma(0.8) * 1000:.1f} mm at 0.8 m), holes at depth edges (p {m.edge_hole_p}) and on dark (p {m.dark_hole_p}) "
                       f"or specular (p {m.shiny_hole_p}) pixels, {m.depth_unit_m * 1000:.0f} mm quantisation, a hand-eye error per scene "
                       f"(σ {m.calib_trans_sigma_m * 1000:.0f} mm, {m.calib_rot_sigma_deg}° per axis).")
    return "Sensing (docs/EVAL.md \"Sensing\"; the method sees it, the judge measures the true scene): " + " ".join(out) + "\n"


COLOURS = [(66, 133, 244), (219, 68, 55), (244, 180, 0), (15, 157, 88), (171, 71, 188), (0, 172, 193)]  # BGR-ish palette


def bar_chart(res: dict[str, Any], path: Path) -> None:
    """Grouped bars: success % per scene (groups) and method (colours), with Wilson whiskers."""
    import cv2

    t = tally(res["results"])
    scenes, methods = res["scenes"], res["methods"]
    W, H, left, bottom, top = 1100, 520, 70, 70, 40
    legend_h = 24 * len(methods) + 10
    img = np.full((H + legend_h, W, 3), 255, np.uint8)
    ph = H - bottom - top
    y_of = lambda f: int(round(top + ph * (1 - f)))  # noqa: E731
    font = cv2.FONT_HERSHEY_SIMPLEX
    for f in np.linspace(0, 1, 6):
        y = y_of(f)
        cv2.line(img, (left, y), (W - 20, y), (225, 225, 225), 1)
        cv2.putText(img, f"{100 * f:.0f}%", (10, y + 5), font, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    gw = (W - 20 - left) / max(len(scenes), 1)
    bw = gw * 0.8 / max(len(methods), 1)
    for gi, k in enumerate(scenes):
        x0 = left + gi * gw + gw * 0.1
        for mi, m in enumerate(methods):
            kk, nn = t.get((m, k), (0, 0))
            if nn == 0:
                continue
            f = kk / nn
            xa, xb = int(x0 + mi * bw), int(x0 + (mi + 1) * bw - 2)
            c = COLOURS[mi % len(COLOURS)][::-1]
            cv2.rectangle(img, (xa, y_of(f)), (xb, y_of(0)), c, -1)
            lo, hi = wilson(kk, nn)
            xm = (xa + xb) // 2
            cv2.line(img, (xm, y_of(lo)), (xm, y_of(hi)), (30, 30, 30), 1, cv2.LINE_AA)
            for yy in (y_of(lo), y_of(hi)):
                cv2.line(img, (xm - 4, yy), (xm + 4, yy), (30, 30, 30), 1, cv2.LINE_AA)
        label = f"scene {k} ({'seen' if k in SEEN else 'unseen'})"
        cv2.putText(img, label, (int(left + gi * gw + gw * 0.15), H - bottom + 25), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, y_of(0)), (W - 20, y_of(0)), (0, 0, 0), 1)
    cv2.putText(img, "closed-loop success per scene (whiskers: Wilson 95%)", (left, 25), font, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    for mi, m in enumerate(methods):
        y = H + 10 + 24 * mi
        cv2.rectangle(img, (left, y), (left + 18, y + 14), COLOURS[mi % len(COLOURS)][::-1], -1)
        cv2.putText(img, m, (left + 26, y + 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    io.atomic_write_bytes(path, buf.tobytes())


def _caption(img: np.ndarray, lines: list[str]) -> np.ndarray:
    import cv2

    h = 18 * len(lines) + 6
    band = np.full((h, img.shape[1], 3), 255, np.uint8)
    for i, s in enumerate(lines):
        cv2.putText(band, s, (4, 16 + 18 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, img], 0)


def sample(res: dict[str, Any], k: int, per: int, seed: int) -> list[dict]:
    """Up to `per` successes and `per` failures of scene k, spread over the methods, chosen by seed."""
    rng = np.random.default_rng([seed, k])
    rs = [r for r in res["results"] if r["scene"] == k]
    out = []
    for ok in (True, False):
        pool = [r for r in rs if bool(r["success"]) == ok]
        for i in rng.permutation(len(pool))[:per]:
            out.append(pool[int(i)])
    return out


def strip(report: Path, k: int, recs: list[dict]) -> Path | None:
    """One PNG per scene: a row per sampled task (before | affordance overlay | after), captioned."""
    import cv2

    rows = []
    for r in recs:
        from iga_jax.closedloop.run import run_name

        d = report / "frames" / run_name(r["method"], r.get("sensor", "ideal")) / f"scene{k}"
        imgs = [cv2.imread(str(d / f"{r['task_id']}_{n}.jpg")) for n in ("before", "overlay", "after")]
        if any(i is None for i in imgs):
            continue
        sep = np.full((imgs[0].shape[0], 4, 3), 255, np.uint8)
        row = np.concatenate([imgs[0], sep, imgs[1], sep, imgs[2]], 1)
        verdict = "SUCCESS" if r["success"] else "FAILURE"
        rows.append(_caption(row, [f"{verdict} | {r['method']} ({r.get('sensor', 'ideal')}) | {r['task_id']}: \"{r['instruction']}\" ({r['action']} {r['part']})", f"{r['reason'][:95]}"]))
    if not rows:
        return None
    w = max(x.shape[1] for x in rows)
    rows = [np.pad(x, ((0, 8), (0, w - x.shape[1]), (0, 0)), constant_values=255) for x in rows]
    head = _caption(np.full((1, w, 3), 255, np.uint8), [f"scene {k}: before | affordance overlay with the planned action | after"])
    out = report / "strips" / f"scene{k}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", np.concatenate([head, *rows], 0))
    io.atomic_write_bytes(out, buf.tobytes())
    return out


def render(report: str | Path) -> Path:
    """Rewrite DIR/report.md from DIR/results.json and DIR/offline.json (whichever exist)."""
    report = Path(report)
    results = report / "results.json"
    if results.exists():
        res = io.read_json(results, InputError)
        return write_report(res, report, per=int(res.get("strip_samples", 2)))
    section = offline_section(report)
    md = ["# Offline evaluation", "", "No closed-loop results here yet (`iga eval sim --report DIR` adds them).", "", section]
    out = report / "report.md"
    io.atomic_write_text(out, "\n".join(md))
    return out


def _draw(res: dict[str, Any]) -> str:
    from iga_jax.data.sim.synth import draw_name

    return draw_name(res.get("eval_seed"))


def condition_sections(res: dict[str, Any], report: Path) -> list[str]:
    """The per-method tables of one run; with several sensor conditions, the whole set per condition."""
    conds = sensors_of(res)
    md: list[str] = []
    for c in conds:
        rc = for_sensor(res, c) if len(conds) > 1 else res
        chart = "success.png" if c == conds[0] else f"success-{c}.png"
        bar_chart(rc, report / chart)
        if len(conds) > 1:
            md += [f"## Sensor `{c}`", ""]
        md += [table(rc), "", "The box-centre rows are analogues of the paper's GPT+ViT and GPT+DINO baselines: the same rules planner "
               "(not GPT-4) names the target, and the robot acts at the centre of its box.", "", owl_note(rc), ceiling_note(rc),
               "### By primitive" if len(conds) > 1 else "## By primitive", "", by_action(rc), "",
               "### By instructed part" if len(conds) > 1 else "## By instructed part", "", by_part(rc), "",
               f"![success per scene and method, {c}]({chart})", ""]
    return md


def resumed_note(res: dict[str, Any]) -> str:
    n = res.get("resumed_tasks", 0)
    jobs = res.get("jobs")
    of = f" of {jobs}" if jobs is not None else ""
    if not n:
        return f"Resumed: none (0{of} jobs); every task ran in this invocation."
    return (f"Resumed: {res.get('resumed_jobs', '?')}{of} jobs ({n} tasks resumed from an earlier run whose tasks, seeds, criteria, bundle, sensor, "
            f"executor and package version all matched; not counted in tasks/s; their jobs took {res.get('job_seconds', 0):.0f} s of worker time when they ran).")


def write_report(res: dict[str, Any], report: Path, per: int = 2, extra: str = "") -> Path:
    report = Path(report)
    res = {**res, "strip_samples": per}  # so that `render` (after `iga eval --report`) draws the same strips
    io.atomic_write_json(report / "results.json", res)
    strips = [(k, strip(report, k, sample(res, k, per, res["seed"]))) for k in res["scenes"]]
    conds = sensors_of(res)
    side = ["## Sensing conditions side by side", "", sensor_table(res), ""] if len(conds) > 1 else []
    md = [
        "# Closed-loop evaluation in simulation",
        "",
        f"{len(res['results'])} tasks: methods {', '.join(res['methods'])}; scenes {', '.join(map(str, res['scenes']))} "
        f"(1–3 seen models and phrasings, 4–6 held-out) of {_draw(res)}; {res['tasks_per_scene']} tasks per scene; seed {res['seed']}; "
        f"grasp rule `{res.get('grasp_rule') or 'paper'}`; gripper stroke {(res.get('gripper') or {}).get('stroke_m', 0.12) * 100:.1f} cm; "
        f"{res['workers']} worker(s); {res['wall_s']:.0f} s wall, "
        + (f"{res['tasks_per_s']} tasks/s" if res.get("tasks_per_s") else "no task run in this invocation")
        + f", median {res['median_task_s']} s per task; sensor {', '.join(f'`{c}`' for c in conds)}.",
        "",
        resumed_note(res),
        "",
        sensor_note(res),
        "Each cell: successes/tasks (rate) [Wilson 95% interval]. Criteria (docs/EVAL.md): grasp = lifted "
        f"≥ {res['criteria']['grasp_lift_m'] * 100:.0f} cm and held {res['criteria']['grasp_hold_s']:.0f} s by both fingers, first contact on "
        f"the instructed part; push = centre moved ≥ {res['criteria']['push_min_move_m'] * 100:.0f} cm within "
        f"{res['criteria']['push_max_angle_deg']:.0f}° of the instructed direction, or ≥ {res['criteria']['push_closer_min_m'] * 100:.0f} cm closer "
        f"to the goal object, without toppling (> {res['criteria']['topple_deg']:.0f}°).",
        "",
        *side,
        *condition_sections(res, report),
        extra,
        offline_section(report),
        "## Samples (successes and failures per scene)",
        "",
    ]
    for k, p in strips:
        if p is not None:
            md += [f"### Scene {k}", "", f"![scene {k}](strips/{p.name})", ""]
    out = report / "report.md"
    io.atomic_write_text(out, "\n".join(md) + "\n")
    return out
