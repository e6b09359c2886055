"""The closed loop: reload a scene, render, ask a method for an action, execute it, judge it.

One job is (method, scene, sensor): its tasks run in order in one worker process (the method's bundle
and the scene's spec are loaded once per job). Each task starts from a fresh reload of the
stored scene, so tasks are independent and the result does not depend on the worker or the
order. A finished job is written atomically to REPORT/jobs/<method>[-<sensor>]-scene<k>.json; a
rerun resumes a finished job only when everything that decided its outcomes matches (`job_key`:
tasks, seeds, grasp rule, gripper, criteria, the method's bundle, the sensor condition, the
executor's motion and the package version); any other job is rerun.

The sensor condition (closedloop/sensor.py) changes only what the method is handed (depth and
the camera's calibration); the judge reads the simulator's own state.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import io
from iga_jax.geometry import box_from_mask

THUMB_W = 256  # before / overlay / after frames kept per task for the report's strips


def detections_from(scene_json: dict, seg: np.ndarray, live) -> list:
    """Ground-truth detections of the labelled objects (category, box, mask) from the segmentation."""
    from iga_jax.closedloop.methods import Detection
    from iga_jax.data.sim.scene import decode_seg

    obj, _ = decode_seg(seg)
    out = []
    for o in scene_json["objects"]:
        if o["category"] in ("random_urdf", "cube"):
            continue  # distractors: nothing names them
        m = obj == live.bodies[o["id"]]
        if not m.any():
            continue
        out.append(Detection(o["category"], tuple(float(x) for x in box_from_mask(m)), m))
    return out


def gt_affordance(task: dict, seg: np.ndarray, live) -> np.ndarray | None:
    """The task's ground-truth affordance map from the render's segmentation (None if the part is hidden).

    The same function on the same mask as the dataset's affordance_<task>.png (iga_jax.data.sim.scene.generate):
    the render equals the stored image, so this is that map, for generated and stored scenes alike.
    """
    from iga_jax.data.dataset import mask_to_affordance
    from iga_jax.data.sim.scene import decode_seg

    inst = int(task["target"])
    obj, link = decode_seg(seg)
    part = live.links[inst].get(task["part"])
    if part is None:
        return None
    m = (obj == live.bodies[inst]) & (link == part)
    return mask_to_affordance(m) if m.any() else None


def camera_of(live):
    from iga_jax.camera import Intrinsics
    from iga_jax.deploy.inputs import Camera

    c = live.camera()
    return Camera(Intrinsics.from_json(c), np.asarray(c["cam_to_base"], np.float64), None, "sim")


def _thumb(bgr: np.ndarray) -> bytes:
    import cv2

    h, w = bgr.shape[:2]
    small = cv2.resize(bgr, (THUMB_W, round(h * THUMB_W / w)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return buf.tobytes()


def run_task(method, scene_json: dict, spec: dict, task: dict, crit, frames_dir: Path | None, sensor: str = "ideal",
             scene_seed: Any = None, recording=None) -> dict[str, Any]:
    """One task: reload, render, hand the method what `sensor` sees, execute, judge (on the true scene);
    `recording` (closedloop/recording.py TaskRecording) records it for --rerun."""
    import cv2

    from iga_jax.closedloop import execute as ex
    from iga_jax.closedloop.methods import Observation
    from iga_jax.closedloop.sensor import get_sensor, observe
    from iga_jax.data.sim.scene import reload_scene
    from iga_jax.deploy.robots import waypoints
    from iga_jax.errors import IgaError

    t0 = time.perf_counter()
    live = reload_scene(spec)
    try:
        rgb, depth, seg = live.render()
        camera = camera_of(live)
        frame = [t["id"] for t in scene_json["tasks"]].index(task["id"])  # the task's own noise draw, whatever ran before it
        seen = observe(get_sensor(sensor), rgb, depth, camera.T_base_camera, scene_seed=scene_seed, frame=frame)
        camera = dataclasses.replace(camera, T_base_camera=seen.T_base_camera)
        obs = Observation(rgb, seen.depth, camera, task["instruction"], detections_from(scene_json, seg, live), gt_affordance=gt_affordance(task, seg, live))
        t1 = time.perf_counter()
        rec: dict[str, Any] = {"task_id": task["id"], "instruction": task["instruction"], "action": task["action"], "target": task["target"], "part": task["part"],
                               "object_split": task["split"]["object"], "instruction_split": task["split"]["instruction"], "sensor": sensor,
                               "missing_depth_px": int(seen.holes.sum())}
        error = None
        try:
            acted = method.act(obs)
        except IgaError as e:
            acted, error = None, e
            rec.update(success=False, reason=f"refused: {e}", metrics={}, executed=None)
            if getattr(e, "method_info", None):
                rec["method_info"] = e.method_info
        t2 = time.perf_counter()
        if recording is not None:
            recording.planned(live, obs, task, acted, error)
        overlay = None
        if acted is not None:
            from iga_jax.deploy.overlay import render as draw

            result = acted.result.record
            if acted.info:
                rec["method_info"] = acted.info  # e.g. the box a box-centre method acted on
            overlay = draw(rgb, acted.result.affordance, result)
            act = result["action"]
            rec["primitive"] = act["primitive"]
            if act["primitive"] != task["action"]:
                rec.update(success=False, reason=f"planner chose {act['primitive']}, the task is a {task['action']}", metrics={}, executed=act)
            else:
                # The executor replays the controller's action as a robot would: the push's approach
                # and line, and the grasp's opening, are the controller's (deploy/geometry/).
                out, _ = ex.execute(live, waypoints(act), task, crit, gripper=getattr(method, "gripper", None),
                                    on_step=recording.on_step if recording is not None else None)
                rec.update(success=out.success, reason=out.reason, metrics=out.metrics, executed=act)
            rec["target_chosen"] = result["target"]
            rec["planner"] = result["planner"]
            rec["controller_ms"] = result["timings_ms"]
        if recording is not None:
            recording.finished(live, rec)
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


@dataclasses.dataclass(frozen=True)
class Job:
    """One (method, scene) job: what a spawned worker needs (picklable), and its file under REPORT/jobs."""

    method: str
    scene: int
    scene_json: dict
    sim_spec: dict
    task_ids: list[str]
    criteria: dict
    method_kw: dict
    report: str
    seed: int
    eval_seed: int | None
    sensor: str = "ideal"  # closedloop/sensor.py: what the method is handed
    recording: dict | None = None  # --rerun: this job's part file (closedloop/recording.py plan)


def run_name(method: str, sensor: str) -> str:
    """The job's and the frames' folder name: the method, tagged with the sensor unless ideal."""
    return method if sensor == "ideal" else f"{method}-{sensor}"


def method_fingerprint(method: str, method_kw: dict) -> dict[str, Any]:
    """What identifies the method's own inputs: the bundle's sealed model card (card_sha256 hashes
    every file of it) for the bundle methods, the detector for box-center-owl; {} for the others."""
    from iga_jax.bundle import SEAL_FIELD

    def card(b):
        if not b:
            return None
        try:
            return json.loads(Path(b, "model_card.json").read_text()).get(SEAL_FIELD)
        except (OSError, ValueError):
            return None

    if method == "iganet":
        return {"bundle": card(method_kw.get("bundle"))}
    if method == "iganet-noaug":
        return {"bundle": card(method_kw.get("bundle_noaug"))}
    if method == "box-center-owl":
        return {"owl": method_kw.get("owl"), "owl_threshold": method_kw.get("owl_threshold"), "bundle": card(method_kw.get("bundle"))}
    return {}


def job_key(job: Job) -> dict[str, Any]:
    """Everything that decided a job's outcomes; a finished job is resumed only when all of it matches.
    The executor's settings (pad contact, speeds, force) are in it: a job run by another executor
    is rerun, not resumed; so is one of another package version (the controller may have changed)."""
    from iga_jax import __version__
    from iga_jax.closedloop.execute import Motion
    from iga_jax.closedloop.sensor import sensor_record

    key = {"task_ids": list(job.task_ids), "seed": job.seed, "eval_seed": job.eval_seed, "grasp_rule": job.method_kw.get("grasp_rule"),
           "gripper": job.method_kw.get("gripper"), "criteria": dict(job.criteria), "method": method_fingerprint(job.method, job.method_kw),
           "sensor": sensor_record(job.sensor), "motion": dataclasses.asdict(Motion()), "version": __version__}
    return json.loads(json.dumps(key))  # as it is stored (tuples become lists), so that equality is the test


def _job(job: Job) -> dict[str, Any]:
    method_name, k, scene_json, spec, task_ids = job.method, job.scene, job.scene_json, job.sim_spec, job.task_ids
    crit_dict, method_kw, report, seed, eval_seed = job.criteria, job.method_kw, job.report, job.seed, job.eval_seed
    from iga_jax.closedloop.execute import Criteria
    from iga_jax.closedloop.methods import make_method

    key_now = job_key(job)
    name = run_name(method_name, job.sensor)
    path = Path(report) / "jobs" / f"{name}-scene{k}.json"
    if path.is_file():
        try:
            done = json.loads(path.read_text())
        except ValueError:
            done = {}
        if done.get("key") == key_now:
            return {**done, "resumed": True}
    key = json.dumps([method_name, method_kw.get("grasp_rule"), method_kw.get("gripper")], sort_keys=True)
    if key not in _METHOD_CACHE:
        _METHOD_CACHE[key] = make_method(method_name, **method_kw)
    method = _METHOD_CACHE[key]
    crit = Criteria(**crit_dict)
    t0 = time.perf_counter()
    tasks = {t["id"]: t for t in scene_json["tasks"]}
    recs = []
    part = recorder_for(job)
    for i, tid in enumerate(task_ids):
        task_rec = part.task(i, f"{name}, scene {k}, task {tid}", scene_json) if part else None
        r = run_task(method, scene_json, spec, tasks[tid], crit, Path(report) / "frames" / name / f"scene{k}", sensor=job.sensor,
                     scene_seed=(eval_seed, k), recording=task_rec)
        r.update(method=method_name, scene=k, seed=seed)
        recs.append(r)
    if part:
        part.close()
    out = {"method": method_name, "scene": k, "sensor": job.sensor, "tasks": recs, "wall_s": round(time.perf_counter() - t0, 3),
           "grasp_rule": method_kw.get("grasp_rule"), "eval_seed": eval_seed, "gripper": method_kw.get("gripper"), "key": key_now}
    io.atomic_write_json(path, out)
    return out


def recorder_for(job: Job):
    if job.recording is None:
        return None
    from iga_jax.closedloop.recording import PartRecorder
    from iga_jax.gripper import Gripper

    return PartRecorder(job.recording, Gripper.from_dict(job.method_kw.get("gripper") or {}))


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
    eval_seed: int | None = None  # None: the six paper scenes; S: fresh draw S (iga_jax.data.sim.synth.eval_scene)
    sensors: list[str] = dataclasses.field(default_factory=lambda: ["ideal"])  # closedloop/sensor.py conditions, each a full run
    rerun: str | None = None  # --rerun FILE.rrd (closedloop/recording.py)


def load_scenes(spec: EvalSpec) -> dict[int, tuple[dict, dict]]:
    """(scene.json, sim spec) per evaluation scene: from `--eval-data` or generated in memory."""
    out = {}
    for k in spec.scenes:
        if spec.eval_data:
            from iga_jax.data.dataset import Dataset

            ds = Dataset(spec.eval_data)
            sc = next((s for s in ds.scenes("test") if s.raw.get("id") == f"eval-{k}"), None) if hasattr(ds, "scenes") else None
            if sc is None:
                from iga_jax.errors import ConfigError

                raise ConfigError(f"--eval-data {spec.eval_data}: no scene eval-{k} (write it with 'iga data synth --eval-scenes')")
            found = (sc.raw.get("source") or {}).get("eval_seed")
            if found != spec.eval_seed:
                from iga_jax.data.sim import draw_name
                from iga_jax.errors import ConfigError

                raise ConfigError(f"--eval-data {spec.eval_data}: scene eval-{k} is {draw_name(found)}, but {draw_name(spec.eval_seed)} was asked "
                                  "(match --eval-seed to the 'iga data synth --eval-scenes' that wrote it)")
            out[k] = (sc.raw, sc.load_sim())
        else:
            from iga_jax.data.sim import eval_scene
            from iga_jax.gripper import Gripper

            # Grasp tasks are checked against the stroke of the gripper the methods act with (--safety).
            stroke = Gripper.from_dict(spec.method_kw.get("gripper") or {}).stroke_m
            sc, _, sim = eval_scene(k, tasks=max(20, spec.tasks), width=spec.size[0], height=spec.size[1], eval_seed=spec.eval_seed,
                                    grasp_stroke_m=stroke)
            out[k] = (sc, sim)
    return out


def task_order(scene_json: dict, n: int) -> list[str]:
    """The first n tasks of the scene (the scene's own order is already a random draw; --seed does
    not reorder them, so a task's number means the same task in every report of one draw)."""
    ids = [t["id"] for t in scene_json["tasks"]]
    return ids[:n]


def evaluate(spec: EvalSpec, progress: bool = True) -> dict[str, Any]:
    """Run every (method, scene) job, in `spec.workers` spawned processes; returns results.json's dict."""
    import multiprocessing as mp

    from iga_jax.progress import progress_bar

    t0 = time.perf_counter()
    scenes = load_scenes(spec)
    jobs = []
    for s in spec.sensors:
        for m in spec.methods:
            for k in spec.scenes:
                sc, sim = scenes[k]
                jobs.append(Job(m, k, sc, sim, task_order(sc, spec.tasks), spec.criteria, spec.method_kw, str(spec.report), spec.seed, spec.eval_seed, s))
    if spec.rerun:
        from iga_jax.closedloop import recording

        run_rec, parts = recording.plan(spec.rerun, [(run_name(j.method, j.sensor), j.scene, len(j.task_ids)) for j in jobs])
        jobs = [dataclasses.replace(j, recording=r) for j, r in zip(jobs, parts, strict=True)]
    n_tasks = sum(len(j.task_ids) for j in jobs)
    done = []
    bar = progress_bar(n_tasks, unit="task", desc="iga eval sim", enabled=progress)
    if spec.workers <= 1:
        for j in jobs:
            done.append(_job(j))
            bar.update(len(j.task_ids))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(spec.workers, maxtasksperchild=None) as pool:
            for res in pool.imap_unordered(_job, jobs):
                done.append(res)
                bar.update(len(res["tasks"]))
    bar.close()
    if spec.rerun:
        recording.merge(run_rec, sum(1 for j in done if not j.get("resumed")))
    wall = time.perf_counter() - t0
    order = {(j.method, j.scene, j.sensor): i for i, j in enumerate(jobs)}
    done.sort(key=lambda r: order[(r["method"], r["scene"], r.get("sensor", "ideal"))])
    tasks = [t for j in done for t in j["tasks"]]
    task_s = [t["timings_s"]["total"] for t in tasks]
    # Throughput counts only the tasks run by this invocation, not those resumed from jobs/.
    fresh = sum(len(j["tasks"]) for j in done if not j.get("resumed"))
    return {
        "format": "iga-sim-eval", "version": 1, "seed": spec.seed, "eval_seed": spec.eval_seed,
        "grasp_rule": spec.method_kw.get("grasp_rule"), "gripper": spec.method_kw.get("gripper"), "methods": spec.methods, "scenes": spec.scenes, "tasks_per_scene": spec.tasks,
        "workers": spec.workers, "criteria": spec.criteria, "method_options": {k: v for k, v in spec.method_kw.items() if k != "threads"},
        "wall_s": round(wall, 3), "tasks_per_s": round(fresh / wall, 4) if wall > 0 and fresh else None,
        "resumed_tasks": len(tasks) - fresh, "resumed_jobs": sum(1 for j in done if j.get("resumed")), "jobs": len(done),
        "sensors": spec.sensors,
        # Seconds each job took when it ran (resumed ones: in the earlier run), summed over jobs.
        "job_seconds": round(sum(j.get("wall_s", 0.0) for j in done), 3),
        "median_task_s": round(float(np.median(task_s)), 4) if task_s else None, "results": tasks,
        "note": "box-center-* act at a box centre chosen by the rules planner: analogues of the paper's GPT+ViT / GPT+DINO, not GPT-4",
    }
