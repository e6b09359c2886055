"""`iga eval sim --rerun FILE.rrd`: every task of an evaluation in one Rerun recording.

Each task is one step of the `task` timeline (its number in the run: jobs in --methods x --scenes
order, then the job's tasks; `task/summary` names the method, scene and task). On it, at sim_time 0,
what the controller saw and chose (iga_jax.deploy.recording: the RGB, the depth as base-frame
points, the map, the grasp's jaws or the push path) and the objects before, at the start of the
task's slot of `sim_time` (task N from N x TASK_SLOT_S); then, on the simulator's clock from there,
the executed motion:

    world/executed/gripper   the palm and the two fingers as boxes, SAMPLE_HZ times a simulated second
    world/executed/target    the target object's centre at those instants
    world/executed/path      the tool point's path, whole, at the end
    world/objects/before     each object's centre and up axis (an arrow labelled `category #id`) before the action ...
    world/objects/after      ... and after it
    task/verdict             the judge's verdict (success or the reason it failed)

Workers: a job (method, scene) runs in one spawned worker, which writes its tasks to a part file
(`<FILE>.parts/<method>-scene<k>.rrd`, all parts of one recording id); the parent merges the parts
and the viewer layout into FILE (`rerun rrd merge`) when every job is done, and removes them. A job resumed from REPORT/jobs runs no task, so
its tasks are not in the recording (`--overwrite` reruns and records them).
"""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax.deploy.recording import Recording, check_path, import_rerun, temp_path
from iga_jax.errors import IgaError

SAMPLE_HZ = 30.0  # executed-motion samples per simulated second (a 0.3 m/s move: one per cm)
PAD_COLOUR, PALM_COLOUR, TARGET_COLOUR = (200, 200, 215), (90, 90, 110), (255, 80, 200)


def plan(path: str, jobs: list[tuple[str, int, int]]) -> tuple[dict, list[dict]]:
    """The recording of a run: (its settings, one dict per job in `jobs` = [(method, scene, n_tasks)])
    giving the job's part file and the `task` number of its first task."""
    out = check_path(path)
    import_rerun()  # a missing extra fails before any work
    parts = out.with_name(out.name + ".parts")
    shutil.rmtree(parts, ignore_errors=True)  # parts of an interrupted run: its tasks are rerun
    parts.mkdir()
    rid = str(uuid.uuid4())
    first, per_job = 0, []
    for method, scene, n in jobs:
        per_job.append({"part": str(parts / f"{method}-scene{scene}.rrd"), "recording_id": rid, "first_task": first})
        first += n
    return {"path": str(out), "parts": str(parts), "recording_id": rid}, per_job


def merge(run: dict, recorded_jobs: int) -> Path:
    """Merge the part files and the viewer layout (iga_jax.deploy.recording.blueprint) into the recording,
    atomically, with rerun's own `rerun rrd merge`, and remove the parts. With no part (every job
    resumed) the recording holds only the world frame and the layout."""
    import subprocess
    import sys

    from iga_jax.deploy.recording import blueprint

    out, parts = Path(run["path"]), Path(run["parts"])
    files = sorted(parts.glob("*.rrd"))
    if len(files) != recorded_jobs:  # a worker's part is missing: say so rather than write a partial replay
        raise IgaError(f"--rerun: {len(files)} part files in {parts}, expected {recorded_jobs}")
    if not files:
        Recording.open(out, recording_id=run["recording_id"]).close()
    else:
        layout = parts / "layout.rbl"
        blueprint().save("iga", str(layout))
        tmp = temp_path(out)
        r = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "merge", *map(str, files), str(layout), "-o", str(tmp)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            tmp.unlink(missing_ok=True)
            last = (r.stderr.strip().splitlines() or ["no message"])[-1]
            raise IgaError(f"--rerun: merging the {len(files)} part files in {parts} failed: {last}")
        tmp.replace(out)
    shutil.rmtree(parts, ignore_errors=True)
    return out


class TaskRecording:
    """One task's hooks for closedloop/run.py's run_task (see the module docstring)."""

    def __init__(self, rec: Recording, index: int, label: str, scene_json: dict, gripper):
        self.rec, self.index, self.label, self.gripper = rec, index, label, gripper
        self.names = {int(o["id"]): o["category"] for o in scene_json.get("objects", [])}
        self.samples: list[tuple] = []  # (t, box centres, box quaternions, target centre) per sample
        self.target: int | None = None
        self.every = 0

    def planned(self, live, obs, task: dict, acted, error: Exception | None) -> None:
        """What the controller saw and chose (or its refusal), and the objects before the action."""
        rec = self.rec
        rec.start_task(self.index)
        self.target = int(task["target"])
        aff = acted.result.affordance if acted is not None else getattr(error, "affordance", None)
        rec.observation(obs.rgb, obs.depth, obs.camera, aff)
        where = f"\n\n{self.label}, target {self.names.get(self.target, self.target)} ({task['part']}, a {task['action']} task)\n"
        if acted is not None:
            rec.action(acted.result.record, self.gripper, where)
        else:
            rec.refusal(task["instruction"], str(error), where)
        self._objects(live, "before")

    def on_step(self, backend) -> None:
        """GripperBackend's per-step hook: samples the palm, fingers and target SAMPLE_HZ times a simulated
        second (numbers only; `finished` sends them as columns, one call per entity, not one per sample)."""
        if not self.every:
            self.every = max(1, round(1.0 / (SAMPLE_HZ * backend.dt)))
            self.halves = [backend.palm_half, backend.finger_half, backend.finger_half]
            self.tool_below_palm = 2 * backend.finger_half[2] + backend.palm_half[2]
        if backend.step_count % self.every:
            return
        p = backend.p
        pos, orn = p.getBasePositionAndOrientation(backend.uid)
        f0, f1 = p.getLinkState(backend.uid, 0), p.getLinkState(backend.uid, 1)
        body = backend.scene.bodies.get(self.target)
        target = p.getBasePositionAndOrientation(body)[0] if body is not None else (np.nan,) * 3
        self.samples.append((backend.step_count * backend.dt, (pos, f0[4], f1[4]), (orn, f0[5], f1[5]), target))

    def finished(self, live, rec: dict[str, Any]) -> None:
        """The sampled motion, the tool point's path, the objects after and the judge's verdict."""
        rr, stream = self.rec.rr, self.rec.stream
        if self.samples:
            k = len(self.samples)
            times = np.array([s[0] for s in self.samples])
            centres = np.array([s[1] for s in self.samples], np.float64)  # [k, 3 boxes, 3]
            quats = np.array([s[2] for s in self.samples], np.float64)
            target = np.array([s[3] for s in self.samples], np.float64)
            index = [rr.TimeColumn("task", sequence=[self.index] * k), rr.TimeColumn("sim_time", duration=self.rec.sim_origin + times)]
            stream.send_columns("world/executed/gripper", indexes=index, columns=rr.Boxes3D.columns(
                centers=centres.reshape(-1, 3), quaternions=quats.reshape(-1, 4), half_sizes=np.tile(self.halves, (k, 1)),
                colors=np.tile([PALM_COLOUR, PAD_COLOUR, PAD_COLOUR], (k, 1)), fill_mode=["solid"] * (3 * k)).partition([3] * k))
            if np.isfinite(target).all():
                stream.send_columns("world/executed/target", indexes=index, columns=rr.Points3D.columns(
                    positions=target, colors=[TARGET_COLOUR] * k, radii=[0.006] * k).partition([1] * k))
            # The tool point: the fingertips' bottom, below the palm centre (the tool points straight down).
            self.rec.set_sim_time(float(times[-1]))
            path = centres[:, 0] - [0.0, 0.0, self.tool_below_palm]
            self.rec.log("world/executed/path", rr.LineStrips3D([path], colors=[TARGET_COLOUR], radii=0.0015))
        self._objects(live, "after")
        verdict = "success" if rec.get("success") else "failure"
        self.rec.log("task/verdict", rr.TextDocument(f"**{verdict}**: {rec.get('reason', '')}\n\n{self.label}", media_type="text/markdown"))

    def _objects(self, live, when: str) -> None:
        from iga_jax.data.sim.scene import quat_up  # the judge's up axis (its topple check)

        rr = self.rec.rr
        ids = sorted(k for k in live.bodies if k != 0)  # 0 is the table
        poses = [live.pose(k) for k in ids]
        up = [quat_up(q) * 0.06 for _, q in poses]  # unit already: a rotation's column
        colour = (120, 200, 255) if when == "before" else (255, 160, 60)
        self.rec.log(f"world/objects/{when}", rr.Arrows3D(origins=[pos for pos, _ in poses], vectors=up, colors=[colour], radii=0.002,
                                                          show_labels=False,  # on hover: ten labels hide the scene
                                                          labels=[f"{self.names.get(k, 'object')} #{k} ({when})" for k in ids]))


class PartRecorder:
    """A job's part file (opened in the worker that runs the job)."""

    def __init__(self, part: dict, gripper):
        self.part, self.gripper = part, gripper
        self.rec = Recording.open(part["part"], recording_id=part["recording_id"], layout=False)  # the parent adds the layout once

    def task(self, i: int, label: str, scene_json: dict) -> TaskRecording:
        return TaskRecording(self.rec, self.part["first_task"] + i, label, scene_json, self.gripper)

    def close(self) -> None:
        self.rec.close()
