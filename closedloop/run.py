"""The closed loop: reload a scene, render, ask a method for an action, execute it, judge it.

One job is (method, scene): its tasks run in order in one worker process (the method's bundle
and the scene's spec are loaded once per job). Each task starts from a fresh reload of the
stored scene, so tasks are independent and the result does not depend on the worker or the
order. A finished job is written atomically to REPORT/jobs/<method>-scene<k>.json; a rerun
skips finished jobs (an interrupted evaluation resumes).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import io

THUMB_W = 256  # before / overlay / after frames kept per task for the report's strips


def detections_from(scene_json: dict, seg: np.ndarray, live) -> list:
    """Ground-truth detections of the labelled objects (category, box, mask) from the segmentation."""
    from closedloop.methods import Detection
    from data.sim.scene import decode_seg

    obj, _ = decode_seg(seg)
    out = []
    for o in scene_json["objects"]:
        if o["category"] in ("random_urdf", "cube"):
            continue  # distractors: nothing names them
        m = obj == live.bodies[o["id"]]
        if not m.any():
            continue
        ys, xs = np.nonzero(m)
        out.append(Detection(o["category"], (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)), m))
    return out


def camera_of(live):
    from deploy.geometry import Intrinsics
    from deploy.inputs import Camera

    c = live.camera()
    K = Intrinsics(c["width"], c["height"], c["fx"], c["fy"], c["cx"], c["cy"])
    return Camera(K, np.asarray(c["cam_to_base"], np.float64), None, "sim")


def surface_points(depth: np.ndarray, camera, stride: int = 2) -> np.ndarray:
    """Base-frame points [N, 3] of every valid depth pixel (every `stride`-th row and column)."""
    K, T = camera.intrinsics, camera.T_base_camera
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    z = depth[::stride, ::stride]
    ok = np.isfinite(z) & (z > 0)
    u, v, z = u[ok].astype(np.float64), v[ok].astype(np.float64), z[ok].astype(np.float64)
    pc = np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], 1)
    return pc @ T[:3, :3].T + T[:3, 3]


def sim_push(action: dict, depth: np.ndarray, camera, crit, min_height: float = 0.01, gap: float = 0.015) -> dict:
    """The controller's push (a point on the target and a direction) as the sim executes it.

    A straight push `crit.push_length_m` long, `crit.push_height_m` above the table, starting
    behind the object. The object's back edge comes from the depth image alone: the surface
    points higher than `min_height` within 2 cm of the push line form runs along it; the run
    through the push point, followed backwards until a gap wider than `gap`, ends at the edge,
    and the push starts `crit.push_clearance_m` beyond it. No simulator state is used.
    """
    d = np.asarray(action["direction"][:2], np.float64)
    d /= max(float(np.linalg.norm(d)), 1e-9)
    n = np.array([-d[1], d[0]])
    p = np.asarray(action["start"][:2], np.float64)
    pts = surface_points(depth, camera)
    pts = pts[pts[:, 2] > min_height]
    rel = pts[:, :2] - p
    along, perp = rel @ d, np.abs(rel @ n)
    a = np.sort(along[(perp < 0.02) & (np.abs(along) < 0.25)])
    back = 0.0
    for x in a[a <= 0][::-1]:  # from the push point backwards
        if back - x > gap:
            break
        back = float(x)
    edge = -back
    start = np.r_[p - d * (edge + crit.push_clearance_m), crit.push_height_m]
    end = start + np.r_[d, 0.0] * crit.push_length_m
    return {**action, "start": start.tolist(), "end": end.tolist(), "direction": [float(d[0]), float(d[1]), 0.0], "length": crit.push_length_m,
            "sim_push": {"edge_behind_point_m": round(edge, 4), "controller_start": action["start"]}}


def _thumb(bgr: np.ndarray) -> bytes:
    import cv2

    h, w = bgr.shape[:2]
    small = cv2.resize(bgr, (THUMB_W, round(h * THUMB_W / w)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return buf.tobytes()


def run_task(method, scene_json: dict, spec: dict, task: dict, crit, frames_dir: Path | None) -> dict[str, Any]:
    import cv2

    from closedloop.methods import Observation
    from data.sim import execute as ex
    from data.sim.scene import reload_scene
    from deploy.robots import waypoints
    from iga_jax.errors import IgaError

    t0 = time.perf_counter()
    live = reload_scene(spec)
    try:
        rgb, depth, seg = live.render()
        camera = camera_of(live)
        obs = Observation(rgb, depth, camera, task["instruction"], detections_from(scene_json, seg, live))
        t1 = time.perf_counter()
        rec: dict[str, Any] = {"task_id": task["id"], "instruction": task["instruction"], "action": task["action"], "target": task["target"], "part": task["part"],
                               "object_split": task["split"]["object"], "instruction_split": task["split"]["instruction"]}
        try:
            result = method.act(obs)
        except IgaError as e:
            result = None
            rec.update(success=False, reason=f"refused: {e}", metrics={}, executed=None)
            if getattr(e, "method_info", None):
                rec["method_info"] = e.method_info
        t2 = time.perf_counter()
        overlay = None
        if result is not None:
            from deploy.overlay import render as draw

            if result.get("_method"):
                rec["method_info"] = result.pop("_method")  # e.g. the box a box-centre method acted on
            result.pop("_method", None)
            overlay = draw(rgb, result.pop("_affordance"), result)
            act = result["action"]
            rec["primitive"] = act["primitive"]
            if act["primitive"] != task["action"]:
                rec.update(success=False, reason=f"planner chose {act['primitive']}, the task is a {task['action']}", metrics={}, executed=act)
            else:
                if act["primitive"] == "push":
                    act = sim_push(act, depth, camera, crit)
                out, _ = ex.execute(live, waypoints(act), task, crit)
                rec.update(success=out.success, reason=out.reason, metrics=out.metrics, executed=act)
            rec["target_chosen"] = result["target"]
            rec["planner"] = result["planner"]
            rec["controller_ms"] = result["timings_ms"]
        t3 = time.perf_counter()
        after = live.render()[0]
        if frames_dir is not None:
            frames_dir.mkdir(parents=True, exist_ok=True)
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            io.atomic_write_bytes(frames_dir / f"{task['id']}_before.jpg", _thumb(bgr))
            io.atomic_write_bytes(frames_dir / f"{task['id']}_overlay.jpg", _thumb(overlay if overlay is not None else bgr))
            io.atomic_write_bytes(frames_dir / f"{task['id']}_after.jpg", _thumb(cv2.cvtColor(after, cv2.COLOR_RGB2BGR)))
        rec["timings_s"] = {"reload_render": round(t1 - t0, 4), "method": round(t2 - t1, 4), "execute": round(t3 - t2, 4), "total": round(time.perf_counter() - t0, 4)}
        return rec
    finally:
        live.close()


# ---------------------------------------------------------------- jobs and workers

_METHOD_CACHE: dict[str, Any] = {}


def _job(args: tuple) -> dict[str, Any]:
    (method_name, k, scene_json, spec, task_ids, crit_dict, method_kw, report, seed) = args
    from closedloop.methods import make_method
    from data.sim.execute import Criteria

    path = Path(report) / "jobs" / f"{method_name}-scene{k}.json"
    if path.is_file():
        done = json.loads(path.read_text())
        # Resume only a job of the same tasks (a rerun with another --tasks or --seed redoes it).
        if [t.get("task_id") for t in done.get("tasks", [])] == list(task_ids) and all(t.get("seed") == seed for t in done["tasks"]):
            return {**done, "resumed": True}
    if method_name not in _METHOD_CACHE:
        _METHOD_CACHE[method_name] = make_method(method_name, **method_kw)
    method = _METHOD_CACHE[method_name]
    crit = Criteria(**crit_dict)
    t0 = time.perf_counter()
    tasks = {t["id"]: t for t in scene_json["tasks"]}
    recs = []
    for tid in task_ids:
        r = run_task(method, scene_json, spec, tasks[tid], crit, Path(report) / "frames" / method_name / f"scene{k}")
        r.update(method=method_name, scene=k, seed=seed)
        recs.append(r)
    job = {"method": method_name, "scene": k, "tasks": recs, "wall_s": round(time.perf_counter() - t0, 3)}
    io.atomic_write_json(path, job)
    return job


@dataclasses.dataclass
class EvalSpec:
    methods: list[str]
    scenes: list[int]
    tasks: int
    seed: int
    workers: int
    report: Path
    method_kw: dict
    criteria: dict
    eval_data: str | None = None
    size: tuple[int, int] = (640, 480)


def load_scenes(spec: EvalSpec) -> dict[int, tuple[dict, dict]]:
    """(scene.json, sim spec) per evaluation scene: from `--eval-data` or generated in memory."""
    out = {}
    for k in spec.scenes:
        if spec.eval_data:
            from data.dataset import Dataset

            ds = Dataset(spec.eval_data)
            sc = next((s for s in ds.scenes("test") if s.raw.get("id") == f"eval-{k}"), None) if hasattr(ds, "scenes") else None
            if sc is None:
                from iga_jax.errors import ConfigError

                raise ConfigError(f"--eval-data {spec.eval_data}: no scene eval-{k} (write it with 'iga data synth --eval-scenes')")
            out[k] = (sc.raw, sc.load_sim())
        else:
            from data.sim import eval_scene

            sc, _, sim = eval_scene(k, tasks=max(20, spec.tasks), width=spec.size[0], height=spec.size[1])
            out[k] = (sc, sim)
    return out


def task_order(scene_json: dict, n: int, seed: int) -> list[str]:
    """The first n tasks of the scene (the scene's own order is already a random draw)."""
    ids = [t["id"] for t in scene_json["tasks"]]
    return ids[:n]


def evaluate(spec: EvalSpec, progress: bool = True) -> dict[str, Any]:
    """Run every (method, scene) job, in `spec.workers` spawned processes; returns results.json's dict."""
    import multiprocessing as mp

    from tqdm import tqdm

    t0 = time.perf_counter()
    scenes = load_scenes(spec)
    jobs = []
    for m in spec.methods:
        for k in spec.scenes:
            sc, sim = scenes[k]
            jobs.append((m, k, sc, sim, task_order(sc, spec.tasks, spec.seed), spec.criteria, spec.method_kw, str(spec.report), spec.seed))
    n_tasks = sum(len(j[4]) for j in jobs)
    done = []
    bar = tqdm(total=n_tasks, unit="task", desc="iga eval sim", disable=None if progress else True)
    if spec.workers <= 1:
        for j in jobs:
            done.append(_job(j))
            bar.update(len(j[4]))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(spec.workers, maxtasksperchild=None) as pool:
            for res in pool.imap_unordered(_job, jobs):
                done.append(res)
                bar.update(len(res["tasks"]))
    bar.close()
    wall = time.perf_counter() - t0
    order = {(m, k): i for i, (m, k) in enumerate((j[0], j[1]) for j in jobs)}
    done.sort(key=lambda r: order[(r["method"], r["scene"])])
    tasks = [t for j in done for t in j["tasks"]]
    task_s = [t["timings_s"]["total"] for t in tasks]
    # Throughput counts only the tasks run by this invocation, not those resumed from jobs/.
    fresh = sum(len(j["tasks"]) for j in done if not j.get("resumed"))
    return {
        "format": "iga-sim-eval", "version": 1, "seed": spec.seed, "methods": spec.methods, "scenes": spec.scenes, "tasks_per_scene": spec.tasks,
        "workers": spec.workers, "criteria": spec.criteria, "method_options": {k: v for k, v in spec.method_kw.items() if k != "threads"},
        "wall_s": round(wall, 3), "tasks_per_s": round(fresh / wall, 4) if wall > 0 and fresh else None,
        "resumed_tasks": len(tasks) - fresh,
        # Seconds each job took when it ran (resumed ones: in the earlier run), summed over jobs.
        "job_seconds": round(sum(j.get("wall_s", 0.0) for j in done), 3),
        "median_task_s": round(float(np.median(task_s)), 4) if task_s else None, "results": tasks,
        "note": "box-center-* act at a box centre chosen by the rules planner: analogues of the paper's GPT+ViT / GPT+DINO, not GPT-4",
    }
