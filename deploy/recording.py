"""`--rerun FILE.rrd`: a 3-D recording of what the controller saw and chose, for Rerun's viewer.

    rec = Recording.open("run.rrd")           # imports rerun-sdk (the `viz` extra) here, not before
    rec.start_task(0)                         # one step on the `task` timeline; clears the last task's drawings
    rec.observation(rgb, depth, camera, aff)  # the image, the point cloud in the base frame, the map
    rec.action(result.record, gripper)        # the grasp's jaws at the planned opening, or the push path
    rec.close()                               # FILE appears complete (temp file + rename)

Entities (base frame, metres, z up; `world/camera` is the camera's pose, `world/camera/image` its pinhole):

    world/camera/image/rgb         the RGB frame (JPEG)
    world/camera/image/affordance  the map blended onto the RGB where it is non-zero (deploy/overlay.py's JET blend), a JPEG
                                   drawn over world/camera/image/rgb (hide it to see the bare frame)
    world/camera/image/action      the grasp axis or push arrow on the image (deploy/overlay.py's geometry)
    world/points                   the depth as points in the base frame, every POINT_STRIDE-th pixel, RGB colours
    world/affordance               those points where the map is >= AFFORDANCE_POINT_FRACTION of its peak, JET colours
    world/action/grasp/{jaws,approach,tcp}   two finger boxes at the planned opening (iga_jax/gripper.py), the
                                   descent from the pre-grasp pose, the tool point
    world/action/push/{path,points}          approach -> contact -> end, and the three points labelled
    task/summary                   markdown: instruction, primitive, target, planner, refusal reason

Timelines: `task` (a sequence, one step per task: at step N the viewer shows task N as it ended) and
`sim_time` (seconds of simulated time: task N's begins at N x TASK_SLOT_S, where the controller logs,
and the simulator's motion follows, iga_jax.closedloop.recording; scrubbing it plays the tasks one
after another, none overlapping, since a task's motion lasts a few simulated seconds).

rerun is imported only here and only by `Recording.open`: deploy/ imports without it and without the
training stack (tests/test_light_env.py).
"""

from __future__ import annotations

import math
import os
import uuid
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax.errors import ConfigError

APPLICATION_ID = "iga"
POINT_STRIDE = 4  # every 4th pixel each way: 19k points at 640x480, ~0.3 MB a task (120 tasks well under 200 MB)
AFFORDANCE_POINT_FRACTION = 0.2  # the map's points drawn in 3-D: where it is at least this fraction of its peak
JPEG_QUALITY = 85
TASK_SLOT_S = 20.0  # task N's sim_time starts at N x this (a grasp or push runs 2-5 simulated seconds)
APPROACH_M = 0.10  # the pre-grasp height above the grasp (deploy/robots/base.py waypoints' default)
# Entities one task draws; cleared when the next task starts, so the viewer never shows a stale grasp.
PER_TASK = ("world/camera/image/action", "world/camera/image/affordance", "world/points", "world/affordance", "world/action", "world/executed", "world/objects", "task")
GREEN, YELLOW, RED, WHITE, GREY = (60, 220, 60), (250, 210, 40), (230, 60, 60), (240, 240, 240), (180, 180, 190)


def import_rerun():
    """rerun-sdk, or a one-line error naming the extra that installs it."""
    try:
        import rerun
    except ImportError:
        raise ConfigError("--rerun needs rerun-sdk: pip install 'iga-jax[viz]'") from None
    return rerun


def check_path(path: str | os.PathLike) -> Path:
    """`path` as a place a recording can be written, or a one-line error (checked before any work)."""
    path = Path(path)
    if path.suffix != ".rrd":
        raise ConfigError(f"--rerun: expected a .rrd file name, found {str(path)!r}")
    if not path.parent.is_dir():
        raise ConfigError(f"--rerun {path}: the folder {str(path.parent)!r} does not exist")
    return path


def temp_path(path: Path) -> Path:
    """A unique temp name beside `path` (same filesystem, so the final rename is atomic)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


class Recording:
    """One .rrd being written; see the module docstring. Not thread-safe (one per process)."""

    def __init__(self, rr, stream, path: Path, tmp: Path | None):
        self.rr, self.stream, self.path, self._tmp = rr, stream, path, tmp
        self._origin = 0.0  # the current task's start on the sim_time timeline

    @classmethod
    def open(cls, path: str | os.PathLike, *, recording_id: str | None = None, atomic: bool = True, layout: bool = True) -> Recording:
        """Start writing `path` (atomic: into a temp file renamed on close), with the viewer layout
        `blueprint()` unless `layout` is False. Parts of one recording (iga eval sim's workers) share
        `recording_id`."""
        rr = import_rerun()
        path = check_path(path)
        tmp = temp_path(path) if atomic else None
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4()), send_properties=False)
        stream.save(str(tmp or path), default_blueprint=blueprint() if layout else None)
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        return cls(rr, stream, path, tmp)

    # ---- time

    def start_task(self, index: int) -> None:
        """Task `index` on the `task` timeline, at the start of its slot of sim_time; the last task's
        drawings are cleared (logged after the clear at the same time, this task's drawings stay)."""
        self.stream.set_time("task", sequence=int(index))
        self._origin = int(index) * TASK_SLOT_S
        self.set_sim_time(0.0)
        for entity in PER_TASK:
            self.stream.log(entity, self.rr.Clear(recursive=True))

    @property
    def sim_origin(self) -> float:
        """Where the current task begins on the sim_time timeline (seconds)."""
        return self._origin

    def set_sim_time(self, seconds: float) -> None:
        """`seconds` since the current task began."""
        self.stream.set_time("sim_time", duration=self._origin + float(seconds))

    def log(self, entity: str, *archetypes: Any) -> None:
        self.stream.log(entity, *archetypes)

    # ---- what the controller saw

    def observation(self, rgb: np.ndarray, depth: np.ndarray | None, camera, affordance: np.ndarray | None, *, max_depth: float = 2.0) -> None:
        """The RGB frame, its pinhole (and pose) when a camera is given, the depth as base-frame points,
        and the affordance map on the image and on the points."""
        rr = self.rr
        h, w = rgb.shape[:2]
        if camera is not None:
            K, T = camera.intrinsics, np.asarray(camera.T_base_camera, np.float64)
            self.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            self.log("world/camera/image", rr.Pinhole(image_from_camera=K.K.tolist(), resolution=[w, h],
                                                      camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1))
        self.log("world/camera/image/rgb", rr.EncodedImage(contents=encode(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), media_type="image/jpeg"))
        if affordance is not None:
            # A JPEG of overlay.py's blend rather than an RGBA PNG of the map: 3-10x cheaper to encode and
            # smaller; the values themselves are on world/affordance's points.
            from iga_jax.deploy.overlay import _heat  # the one heatmap blend (--overlay's)

            self.log("world/camera/image/affordance", rr.EncodedImage(contents=encode(_heat(rgb, affordance)), media_type="image/jpeg",
                                                                      draw_order=1.0))
        if camera is None or depth is None:
            return
        points, colours, aff = cloud(rgb, depth, camera, affordance, max_depth=max_depth)
        self.log("world/points", rr.Points3D(points, colors=colours, radii=0.0015))
        if aff is not None and aff.size and float(aff.max()) > 0:
            hot = aff >= AFFORDANCE_POINT_FRACTION * float(aff.max())
            jet = cv2.applyColorMap((aff[hot] / aff.max() * 255).astype(np.uint8)[:, None], cv2.COLORMAP_JET)[:, 0, ::-1]
            self.log("world/affordance", rr.Points3D(points[hot] + [0, 0, 0.001], colors=jet, radii=0.003))

    # ---- what it chose

    def action(self, record: dict[str, Any], gripper, extra: str = "") -> None:
        """The action of a control step (action.json's record): the 3-D grasp with the gripper's jaws, or
        the push path, and in every mode its drawing on the image; the summary text (+ `extra`)."""
        rr, act = self.rr, record["action"]
        g = record.get("overlay") or {}
        if act["primitive"] == "grasp" and "point" in g:
            p, d = np.asarray(g["point"], np.float64), np.asarray(g["jaw_dir"], np.float64)
            half = g["jaw_len_px"] / 2
            self.log("world/camera/image/action", rr.LineStrips2D([[p - d * half, p + d * half]], colors=[GREEN], radii=1.5))
        elif "start" in g:
            strip = [g["start"], *([g["contact"]] if "contact" in g else []), g["end"]]
            self.log("world/camera/image/action", rr.LineStrips2D([strip], colors=[YELLOW], radii=1.5))
        if act.get("frame") == "base" and act["primitive"] == "grasp":
            centres, halves, quats = jaw_boxes(act, gripper)
            x, y, z = act["position"]
            self.log("world/action/grasp/jaws", rr.Boxes3D(centers=centres, half_sizes=halves, quaternions=quats, colors=[GREEN],
                                                           fill_mode="solid", labels=[f"opening {act['opening_m'] * 1000:.0f} mm", ""]))
            self.log("world/action/grasp/approach", rr.LineStrips3D([[[x, y, z + APPROACH_M], [x, y, z]]], colors=[WHITE], radii=0.001))
            self.log("world/action/grasp/tcp", rr.Points3D([[x, y, z]], colors=[RED], radii=0.004, labels=[f"grasp {act['angle_deg']:.0f} deg"]))
        elif act.get("frame") == "base":
            pts = [act["approach"], act["contact"], act["end"]] if "approach" in act else [act["start"], act["end"]]
            names = ["approach", "contact", "end"] if "approach" in act else ["start", "end"]
            self.log("world/action/push/path", rr.LineStrips3D([pts], colors=[YELLOW], radii=0.002))
            self.log("world/action/push/points", rr.Points3D(pts, colors=[RED, WHITE, YELLOW][: len(pts)], radii=0.004, labels=names))
        self.log("task/summary", self.rr.TextDocument(summary_markdown(record) + extra, media_type="text/markdown"))

    def refusal(self, instruction: str, reason: str, extra: str = "") -> None:
        self.log("task/summary", self.rr.TextDocument(f"**{instruction}**\n\nrefused: {reason}\n{extra}", media_type="text/markdown"))

    # ---- end

    def close(self) -> Path:
        """Flush and finish the file (renamed into place when atomic); returns its path."""
        self.stream.flush()
        self.stream.disconnect()
        if self._tmp is not None:
            os.replace(self._tmp, self.path)
            self._tmp = None
        return self.path

    def discard(self) -> None:
        """Stop writing and remove the unfinished temp file (a failed run leaves no half recording)."""
        self.stream.disconnect()
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None


def blueprint():
    """The viewer's layout: the 3-D scene large; the camera image (RGB, map, action), the plan and the
    verdict beside it; the side panels folded."""
    import rerun.blueprint as rrb

    side = rrb.Vertical(rrb.Spatial2DView(origin="/world/camera/image", name="camera: RGB, map, action"),
                        rrb.TextDocumentView(origin="/task/summary", name="plan"),
                        rrb.TextDocumentView(origin="/task/verdict", name="verdict"), row_shares=[3, 2, 1])
    return rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="/world", name="base frame"), side, column_shares=[3, 2]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"), rrb.TimePanel(state="collapsed"))


# ---------------------------------------------------------------- pure helpers (tested without rerun)


def encode(bgr: np.ndarray) -> bytes:
    """JPEG bytes for rr.EncodedImage (compressed: 120 tasks of raw frames would be ~110 MB of RGB alone)."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"could not encode a {bgr.shape} image as JPEG")
    return buf.tobytes()


def cloud(rgb: np.ndarray, depth: np.ndarray, camera, affordance: np.ndarray | None, *, max_depth: float,
          stride: int = POINT_STRIDE) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Base-frame points [N, 3] (float32) of every `stride`-th valid depth pixel, their RGB [N, 3] and map values [N].

    The strided depth is a smaller image of the same camera (focal lengths and centre / stride), so
    the points are exactly the full image's at those pixels (deploy/geometry/heightmap.py base_points)."""
    from iga_jax.deploy.geometry import Intrinsics, base_points

    K = camera.intrinsics
    sub = Intrinsics(0, 0, K.fx / stride, K.fy / stride, K.cx / stride, K.cy / stride)
    d = np.asarray(depth)[::stride, ::stride]
    pts, idx = base_points(d, sub, np.asarray(camera.T_base_camera, np.float64), max_depth)
    colours = np.asarray(rgb)[::stride, ::stride].reshape(-1, 3)[idx]
    aff = None if affordance is None else np.asarray(affordance, np.float32)[::stride, ::stride].reshape(-1)[idx]
    return pts.astype(np.float32), colours, aff


def jaw_boxes(action: dict[str, Any], gripper) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres [2, 3], half sizes [2, 3] and quaternions (x, y, z, w) [2, 4] of the two finger pads of a
    3-D grasp: the inner faces `opening_m` apart along the jaw axis (angle_deg about base z), the pads
    `finger_length_m` tall from the tool point up (iga_jax/gripper.py)."""
    x, y, z = (float(c) for c in action["position"])
    a = math.radians(float(action["angle_deg"]))
    axis = np.array([math.cos(a), math.sin(a), 0.0])
    off = float(action["opening_m"]) / 2 + gripper.finger_thickness_m / 2
    centre = np.array([x, y, z + gripper.finger_length_m / 2])
    centres = np.stack([centre - axis * off, centre + axis * off])
    half = [gripper.finger_thickness_m / 2, gripper.finger_width_m / 2, gripper.finger_length_m / 2]
    q = [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]
    return centres, np.array([half, half]), np.array([q, q])


def summary_markdown(record: dict[str, Any]) -> str:
    act, t = record["action"], record.get("target") or {}
    lines = [f"**{record.get('instruction', '')}**", "", f"- {act['primitive']} ({record.get('mode', '?')}, rule {record.get('grasp_rule', '?')})"]
    if act["primitive"] == "grasp" and "opening_m" in act:
        lines.append(f"- angle {act['angle_deg']:.1f} deg, opening {act['opening_m'] * 1000:.0f} mm")
    if t:
        lines.append(f"- target: {t.get('category') or 'affordance region'} ({t.get('chosen_by', '')})")
    planner = record.get("planner") or {}
    if planner:
        lines.append(f"- planner: {planner.get('planner', '?')}" + (" (fallback)" if record.get("fallback") else ""))
    return "\n".join(lines) + "\n"


def read_rows(path: str | os.PathLike) -> dict[str, list[dict[str, Any]]]:
    """A recording read back with rerun's own reader (rerun.chunk.RrdReader): per entity, its rows in
    (task, sim_time, logging) order, each {"task": int | None, "sim_time": seconds | None, "t": seconds
    since the task began | None, "<Archetype:field>": value}. Static rows have task None. For tests and
    for looking into a recording without the viewer."""
    import rerun.chunk as rc

    import_rerun()
    out: dict[str, list[dict[str, Any]]] = {}
    for chunk in rc.RrdReader(str(path)).stream().to_chunks():
        rb = chunk.to_record_batch()
        names = [n for n in rb.schema.names if n not in ("rerun.controls.RowId", "log_time", "task", "sim_time")]
        task = rb.column("task").to_pylist() if "task" in rb.schema.names else [None] * rb.num_rows
        # Durations are nanoseconds (timedelta cannot hold them exactly): read them as integers.
        sim = [None if s is None else s / 1e9 for s in rb.column("sim_time").cast("int64").to_pylist()] if "sim_time" in rb.schema.names else [None] * rb.num_rows
        values = {n: rb.column(n).to_pylist() for n in names}
        row_ids = rb.column("rerun.controls.RowId").to_pylist()  # time-ordered ids: the order of logging
        rows = out.setdefault(chunk.entity_path, [])
        for i in range(rb.num_rows):
            t = None if task[i] is None or sim[i] is None else round(sim[i] - task[i] * TASK_SLOT_S, 9)
            rows.append({"task": task[i], "sim_time": sim[i], "t": t, "_row": row_ids[i], **{n: values[n][i] for n in names}})
    for rows in out.values():
        rows.sort(key=lambda r: (-1 if r["task"] is None else r["task"], r["sim_time"] or 0.0, r["_row"]))
        for r in rows:
            del r["_row"]
    return out
