"""Tabletop scenes in PyBullet: sample a spec, build it, settle it, render RGB-D + segmentation,
and turn the segmentation into exact object and part labels and tasks.

A *spec* (`sim.json` next to each scene) holds everything needed to rebuild a scene exactly:
the URDF text of every body, its settled pose, textures, friction, the camera and the light.
`reload_scene(spec)` rebuilds it in a fresh pybullet client (see `LiveScene`), which is what the
closed-loop evaluation acts in. Generation itself ends by applying the settled poses through the
same code path as a reload, so a reloaded scene renders the stored image.

Determinism: each scene draws from its own generator seeded by (seed, scene index), and each
scene is built in a freshly reset simulation with light parameters passed on every render, so
the bytes do not depend on which worker process built it or what it built before.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import camera
from iga_jax.data.dataset import affordance_png, encode_png, mask_axis, mask_boxes, mask_to_affordance
from iga_jax.data.sim import appearance, grammar, objects, textures
from iga_jax.data.sim.appearance import APPEARANCES, appearance_rng, restyle_spec
from iga_jax.gripper import Gripper

SPEC_VERSION = 1
TIME_STEP = 1.0 / 240.0
SOLVER_ITERATIONS = 50
SETTLE_STEPS = 120  # 0.5 s: objects spawn resting, this only lets contacts settle
TABLE_SIZE = (1.6, 1.4, 0.04)
TABLE_CENTER = (0.5, 0.0)
WORKSPACE_X = (0.33, 0.67)
WORKSPACE_Y = (-0.22, 0.22)
NEAR, FAR = 0.1, 3.0
OBJECT_FRICTION = 0.8


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    width: int = 640
    height: int = 480
    targets: tuple[int, int] = (3, 5)  # labeled objects per scene (inclusive range)
    distractors: tuple[int, int] = (1, 3)  # random_urdfs meshes and cubes, no tasks
    scale_jitter: float = 0.12  # relative size jitter of every model
    texture_prob: float = 0.3  # chance that an object's main part gets a texture
    min_part_frac: float = 1.5e-4  # a part needs this fraction of the image's pixels to get a task
    min_part_px: int = 12
    # "default": the colours, 30% textures, table and light above. "strong": on top of that, every part
    # its own colour and material (texture, specular), parts that borrow another object's colour,
    # distractors in the targets' colours, any table, a background behind the table and a wider
    # light, all drawn from a generator of their own, so geometry and labels are the default's.
    appearance: str = "default"
    # "fixed": every model is one of the table's parameter sets (objects.MODELS). "varied": each
    # training model's proportions, handle and spout are drawn afresh (objects.vary) from a generator
    # of its own; held-out models and categories stay exactly the table's.
    shapes: str = "fixed"
    # A grasp task is written only when its part has a piece a gripper of this stroke can close
    # on (part_fits_stroke); otherwise another task is drawn. The robot's default gripper.
    grasp_stroke_m: float = Gripper().stroke_m


def _camera(rng: np.random.Generator, width: int, height: int) -> dict:
    tilt = math.radians(rng.uniform(25, 45))  # from vertical
    az = math.radians(rng.uniform(-10, 10))
    dist = rng.uniform(0.72, 0.86)
    target = [TABLE_CENTER[0] + rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.0]
    eye = [target[0] - dist * math.sin(tilt) * math.cos(az), target[1] - dist * math.sin(tilt) * math.sin(az), dist * math.cos(tilt)]
    up = [math.cos(az), math.sin(az), 0.0]
    return {"width": width, "height": height, "eye": eye, "target": target, "up": up, "fov_deg": float(rng.uniform(42, 50)), "near": NEAR, "far": FAR}


def _table(rng: np.random.Generator) -> dict:
    tex = appearance.table_texture(rng)
    urdf = objects.box_urdf("table", TABLE_SIZE, [1, 1, 1], 0.0)
    pos = [TABLE_CENTER[0], TABLE_CENTER[1], -TABLE_SIZE[2] / 2]
    return {"instance": 0, "kind": "table", "urdf": urdf, "fixed": True, "position": pos, "orientation": [0, 0, 0, 1], "textures": {"-1": tex}, "lateral_friction": 0.6}


def _model_body(rng: np.random.Generator, model: objects.Model, instance: int, cfg: SceneConfig) -> dict:
    scale = float(1.0 + rng.uniform(-cfg.scale_jitter, cfg.scale_jitter))
    parts = objects.lift(model.parts(scale))
    colours = {name: appearance.part_colour(rng, i) for i, (name, _) in enumerate(parts)}
    tex = {}
    if rng.random() < cfg.texture_prob:
        kind = textures.OBJECT_KINDS[int(rng.integers(len(textures.OBJECT_KINDS)))]
        tex["-1"] = {"kind": kind, "seed": int(rng.integers(2**31)), "colour": [1.0, 1.0, 1.0]}
    body = {
        "instance": instance, "kind": "parts", "model": model.name, "category": model.category, "scale": scale,
        "urdf": objects.build_urdf(model.name, parts, colours), "links": {str(i - 1): name for i, (name, _) in enumerate(parts)},
        "colours": colours, "textures": tex, "lateral_friction": OBJECT_FRICTION, "unseen": model.unseen,
    }
    if model != objects.MODELS[model.name]:  # a varied model (--shapes varied): objects.body_model rebuilds it
        body["params"] = dict(model.params)
    return body


def _distractor_body(rng: np.random.Generator, instance: int) -> dict:
    if rng.random() < 0.5:
        s = float(rng.uniform(0.03, 0.05))
        rgba = appearance.hsv(float(rng.random()), float(rng.uniform(0.3, 0.9)), float(rng.uniform(0.4, 0.95)))
        return {"instance": instance, "kind": "parts", "model": "cube", "category": "cube", "scale": s, "urdf": objects.box_urdf("cube", (s, s, s), rgba, 0.05 * (s / 0.04) ** 3, 0.0), "links": {}, "textures": {}, "lateral_friction": OBJECT_FRICTION, "distractor": True, "z_offset": s / 2}
    k = int(rng.integers(1000))
    return {"instance": instance, "kind": "urdf_file", "model": f"random_urdf_{k:03d}", "category": "random_urdf", "file": f"random_urdfs/{k:03d}/{k:03d}.urdf", "size": float(rng.uniform(0.04, 0.07)), "links": {}, "textures": {}, "lateral_friction": OBJECT_FRICTION, "distractor": True}


def sample_spec(rng: np.random.Generator, cfg: SceneConfig, *, unseen_objects: bool | None) -> dict:
    """A scene spec before physics: table, bodies (poses still unset), camera, light.

    unseen_objects: False -> training models only; True -> held-out models only; None -> both.
    """
    if cfg.shapes not in objects.SHAPES:
        raise ValueError(f"shapes: expected one of {', '.join(objects.SHAPES)}, found {cfg.shapes!r}")
    srng = objects.shape_rng(rng) if cfg.shapes == "varied" else None
    pool = objects.models(unseen=unseen_objects)
    cats = sorted({m.category for m in pool})
    n = int(rng.integers(cfg.targets[0], cfg.targets[1] + 1))
    chosen = [cats[i] for i in rng.permutation(len(cats))[: min(n, len(cats))]]  # one instance per category: instructions stay unambiguous
    bodies = []
    for i, cat in enumerate(chosen):
        options = [m for m in pool if m.category == cat]
        model = options[int(rng.integers(len(options)))]
        if srng is not None and not model.unseen:
            model = objects.vary(model, srng, cfg.scale_jitter)
        bodies.append(_model_body(rng, model, i + 1, cfg))
    for j in range(int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))):
        bodies.append(_distractor_body(rng, len(chosen) + j + 1))
    return {
        "version": SPEC_VERSION, "time_step": TIME_STEP, "solver_iterations": SOLVER_ITERATIONS, "gravity": -9.81,
        "table": _table(rng), "bodies": bodies, "camera": _camera(rng, cfg.width, cfg.height), "light": appearance.light(rng),
    }


# ---------------------------------------------------------------- pybullet plumbing


def quat_yaw(yaw: float) -> list[float]:
    """pybullet's quaternion [x, y, z, w] of a rotation by `yaw` (radians) about the base z axis."""
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def quat_matrix(q) -> list[list[float]]:
    """The rotation matrix of pybullet's quaternion [x, y, z, w]."""
    x, y, z, w = q
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]


def quat_up(q) -> np.ndarray:
    """The z axis of a body at pybullet's quaternion [x, y, z, w], in the base frame (quat_matrix's
    third column): what a topple check compares."""
    return np.asarray(quat_matrix(q))[:, 2]


def _urdf_path(text: str) -> str:
    d = Path(tempfile.gettempdir()) / f"iga-urdf-{os.getuid()}"
    d.mkdir(parents=True, exist_ok=True)
    path = d / (hashlib.sha1(text.encode()).hexdigest()[:20] + ".urdf")
    if not path.exists():
        tmp = d / f".{path.name}.{os.getpid()}"
        tmp.write_text(text)
        os.replace(tmp, path)
    return str(path)


@contextlib.contextmanager
def _quiet_stdout():
    """pybullet's C code prints its build time and argv (fds 1 and 2) on import and connect."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def connect():
    """A fresh DIRECT (no display, CPU TinyRenderer) pybullet client."""
    with _quiet_stdout():
        import pybullet as p
        from pybullet_utils import bullet_client

        return bullet_client.BulletClient(connection_mode=p.DIRECT)


def _reset_world(pb, spec: dict) -> None:
    pb.resetSimulation()
    pb.setGravity(0, 0, spec["gravity"])
    pb.setPhysicsEngineParameter(fixedTimeStep=spec["time_step"], numSolverIterations=spec["solver_iterations"], deterministicOverlappingPairs=1)


def _load_body(pb, b: dict, data_path: str) -> int:
    import pybullet as p

    pos = b.get("position", [0, 0, -5])
    orn = b.get("orientation", [0, 0, 0, 1])
    if b["kind"] == "urdf_file":
        uid = pb.loadURDF(os.path.join(data_path, b["file"]), pos, orn, globalScaling=float(b["global_scaling"]), useFixedBase=False)
    else:
        uid = pb.loadURDF(_urdf_path(b["urdf"]), pos, orn, useFixedBase=bool(b.get("fixed")), flags=p.URDF_USE_IMPLICIT_CYLINDER)
    for link in range(-1, pb.getNumJoints(uid)):
        pb.changeDynamics(uid, link, lateralFriction=float(b["lateral_friction"]))
    for link, rgba in b.get("rgba", {}).items():  # --appearance strong: a distractor in a target's colour
        pb.changeVisualShape(uid, int(link), rgbaColor=rgba)
    for link, spec_rgb in b.get("specular", {}).items():
        pb.changeVisualShape(uid, int(link), specularColor=spec_rgb)
    for link, desc in b.get("textures", {}).items():
        pb.changeVisualShape(uid, int(link), textureUniqueId=pb.loadTexture(str(textures.texture_file(desc))))
    return uid


def _apply_poses(pb, uids: dict[int, int], bodies: list[dict]) -> None:
    for b in bodies:
        pb.resetBasePositionAndOrientation(uids[b["instance"]], b["position"], b["orientation"])
        pb.resetBaseVelocity(uids[b["instance"]], [0, 0, 0], [0, 0, 0])


def camera_matrices(cam: dict) -> tuple[list[float], list[float]]:
    import pybullet as p

    view = p.computeViewMatrix(cam["eye"], cam["target"], cam["up"])
    proj = p.computeProjectionMatrixFOV(cam["fov_deg"], cam["width"] / cam["height"], cam["near"], cam["far"])
    return list(view), list(proj)


def intrinsics(cam: dict) -> dict:
    """The scene.json camera of a spec camera: pinhole intrinsics and camera-to-base extrinsics
    (OpenCV axes), from pybullet's matrices through iga_jax.camera, the controller's model.

    TinyRenderer samples pixel (u, v) at (u, v + 1) rather than the pixel centre, hence
    cy = H/2 - 1 and cx = W/2 (measured: deprojection is unbiased with these).
    """
    view, proj = camera_matrices(cam)
    w, h = cam["width"], cam["height"]
    K, T = camera.from_opengl(view, proj, w, h, cx=w / 2.0, cy=h / 2.0 - 1.0)
    return {**K.to_json(), "cam_to_base": T.tolist()}


def render(pb, spec: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb [H,W,3] uint8, depth [H,W] float32 metres (0 = background), seg [H,W] int32)."""
    import pybullet as p

    cam, light = spec["camera"], spec["light"]
    view, proj = camera_matrices(cam)
    w, h = cam["width"], cam["height"]
    # All light parameters on every call: pybullet keeps the last ones otherwise, even across resets.
    _, _, rgba, zbuf, seg = pb.getCameraImage(
        w, h, viewMatrix=view, projectionMatrix=proj, lightDirection=light["direction"], lightColor=light["color"],
        lightDistance=light["distance"], shadow=int(light["shadow"]), lightAmbientCoeff=light["ambient"],
        lightDiffuseCoeff=light["diffuse"], lightSpecularCoeff=light["specular"], renderer=p.ER_TINY_RENDERER,
        flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
    )
    rgb = np.asarray(rgba, np.uint8).reshape(h, w, 4)[..., :3].copy()
    z = np.asarray(zbuf, np.float64).reshape(h, w)
    near, far = cam["near"], cam["far"]
    depth = (far * near / (far - (far - near) * z)).astype(np.float32)
    seg = np.asarray(seg, np.int64).reshape(h, w).astype(np.int32)
    depth[seg < 0] = 0.0
    if "table_surface" in spec:  # --appearance strong: RGB only, depth and segmentation untouched
        appearance.surface_picture(rgb, depth, seg, intrinsics(cam), spec["table_surface"], TABLE_CENTER, TABLE_SIZE)
    if "background" in spec:  # --appearance strong: what the camera sees past the table
        bg = seg < 0
        rgb[bg] = textures.background(spec["background"], w, h)[bg]
    return rgb, depth, seg


def decode_seg(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(object unique id, link index) per pixel; background is (-1, -1), a base link is -1."""
    seg = seg.astype(np.int64)
    bg = seg < 0
    obj = np.where(bg, -1, seg & ((1 << 24) - 1))
    link = np.where(bg, -1, (seg >> 24) - 1)
    return obj, link


@dataclasses.dataclass
class LiveScene:
    """A scene rebuilt in a live pybullet client. `p` is a BulletClient (call pybullet functions on it)."""

    p: Any
    spec: dict
    bodies: dict[int, int]  # instance id -> pybullet body unique id (0 is the table)
    links: dict[int, dict[str, int]]  # instance id -> part name -> link index (-1 = base)

    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb, depth in metres, seg) from the scene's camera and light."""
        return render(self.p, self.spec)

    def camera(self) -> dict:
        return intrinsics(self.spec["camera"])

    def pose(self, instance: int) -> tuple[list[float], list[float]]:
        pos, orn = self.p.getBasePositionAndOrientation(self.bodies[instance])
        return list(pos), list(orn)

    def close(self) -> None:
        self.p.disconnect()


def build(spec: dict, pb=None) -> LiveScene:
    """Build a spec whose poses are all set (a stored sim.json) into `pb` or a new client."""
    import pybullet_data

    pb = pb or connect()
    _reset_world(pb, spec)
    data_path = pybullet_data.getDataPath()
    uids = {0: _load_body(pb, spec["table"], data_path)}
    for b in spec["bodies"]:
        uids[b["instance"]] = _load_body(pb, b, data_path)
    _apply_poses(pb, uids, spec["bodies"])
    links = {b["instance"]: {name: int(k) for k, name in b["links"].items()} for b in spec["bodies"]}
    return LiveScene(pb, spec, uids, links)


def reload_scene(spec: dict | str | os.PathLike, pb=None) -> LiveScene:
    """Rebuild a stored scene (a sim.json dict or path) exactly, in a fresh DIRECT client."""
    if not isinstance(spec, dict):
        import json

        spec = json.loads(Path(spec).read_text())
    if spec.get("version") != SPEC_VERSION:
        from iga_jax.data.dataset import DatasetError

        raise DatasetError(f"sim spec: version: expected {SPEC_VERSION}, found {spec.get('version')!r}")
    return build(spec, pb)


def _place(pb, rng: np.random.Generator, spec: dict) -> dict[int, int]:
    """Load the bodies one by one at random free poses (resampling overlaps), settle, record poses.

    Bodies that find no free spot in 30 tries or leave the table while settling are dropped.
    """
    import pybullet_data

    data_path = pybullet_data.getDataPath()
    _reset_world(pb, spec)
    uids = {0: _load_body(pb, spec["table"], data_path)}
    kept = []
    for b in spec["bodies"]:
        if b["kind"] == "urdf_file":  # scale a random mesh to the sampled size
            probe = pb.loadURDF(os.path.join(data_path, b["file"]), [0, 0, -5])
            lo, hi = pb.getAABB(probe)
            pb.removeBody(probe)
            b["global_scaling"] = float(b["size"] / max(1e-3, max(h - lo_ for h, lo_ in zip(hi, lo, strict=True))))
        uid = _load_body(pb, b, data_path)
        ok = False
        for _ in range(30):
            x, y, yaw = rng.uniform(*WORKSPACE_X), rng.uniform(*WORKSPACE_Y), rng.uniform(-math.pi, math.pi)
            if b["kind"] == "urdf_file":
                pb.resetBasePositionAndOrientation(uid, [x, y, 0.2], quat_yaw(yaw))
                lo, _ = pb.getAABB(uid)
                z = 0.2 - lo[2] + 0.001 - float(pb.getDynamicsInfo(uid, -1)[3][2])
            else:
                z = b.get("z_offset", 0.0) + 0.001
            # pybullet poses are of the base's centre of mass, not of the URDF frame: shift by it.
            com = np.asarray(quat_matrix(quat_yaw(yaw))) @ np.asarray(pb.getDynamicsInfo(uid, -1)[3])
            pb.resetBasePositionAndOrientation(uid, [x + com[0], y + com[1], z + com[2]], quat_yaw(yaw))
            pb.performCollisionDetection()
            # 5 mm clearance from every body placed so far; the table is not checked (objects rest on it).
            if all(not pb.getClosestPoints(uid, uids[o["instance"]], 0.005) for o in kept):
                ok = True
                break
        if not ok:
            pb.removeBody(uid)
            continue
        uids[b["instance"]] = uid
        kept.append(b)
    for _ in range(SETTLE_STEPS):
        pb.stepSimulation()
    final = []
    for b in kept:
        pos, orn = pb.getBasePositionAndOrientation(uids[b["instance"]])
        if pos[2] < -0.02 or not (TABLE_CENTER[0] - 0.7 < pos[0] < TABLE_CENTER[0] + 0.7 and abs(pos[1]) < 0.65):
            pb.removeBody(uids.pop(b["instance"]))
            continue
        b["position"], b["orientation"] = [float(v) for v in pos], [float(v) for v in orn]
        com = np.asarray(quat_matrix(orn)) @ np.asarray(pb.getDynamicsInfo(uids[b["instance"]], -1)[3])
        b["frame_position"] = [float(v) for v in np.asarray(pos) - com]  # the URDF frame's origin
        final.append(b)
    spec["bodies"] = final
    # Render from the same state a reload produces: poses applied, velocities zero.
    _apply_poses(pb, uids, final)
    return uids


# ---------------------------------------------------------------- labels and tasks


def _base_axis(b: dict, part: str) -> tuple[list[float], list[float]]:
    """Centre and major axis (unit, base frame) of a part, from its primitives' points and the pose."""
    parts = dict(objects.lift(objects.body_model(b).parts(b["scale"])))
    pts = objects.part_points([(part, parts[part])])[part]
    R = np.asarray(quat_matrix(b["orientation"]))
    world = pts @ R.T + np.asarray(b["frame_position"])
    c = (world.max(0) + world.min(0)) / 2
    w, v = np.linalg.eigh(np.cov((world - world.mean(0)).T))
    axis = v[:, int(np.argmax(w))]
    if axis[np.argmax(np.abs(axis))] < 0:  # an axis has no sign: make its largest component positive
        axis = -axis
    return c.tolist(), (axis / np.linalg.norm(axis)).tolist()


# Room for the fingers beside what they close on: the controller's smallest margin a side
# (deploy/geometry/grasp.py GRASP_MARGINS_M[-1]; tests/test_sim.py checks the two agree).
GRASP_MIN_MARGIN_M = 0.004


def _covered(prim: objects.Prim, others: list[objects.Prim]) -> bool:
    """Whether another solid primitive of the object lies over all of `prim`'s footprint, from
    its top up (object frame): a bottle's neck under its wider cap. A top-down gripper neither
    sees nor reaches such a piece."""
    pts = prim.points()
    lo, hi = pts.min(0), pts.max(0)
    for o in others:
        if o is prim or not o.collide:
            continue
        q = o.points()
        qlo, qhi = q.min(0), q.max(0)
        if qlo[2] >= hi[2] - 0.001 and (qlo[:2] <= lo[:2] + 1e-6).all() and (qhi[:2] >= hi[:2] - 1e-6).all():
            return True
    return False


def narrowest_piece_m(b: dict, part: str) -> float:
    """The narrowest horizontal width of any solid primitive of `part` of body `b` in its settled
    pose: per primitive, the smallest extent along a horizontal jaw axis (every 5 deg). A parallel
    gripper closes on a part across one such piece (a lid's knob, a handle's bar, a blade) or not at all.
    A piece covered from above by another (`_covered`) does not count."""
    parts = dict(objects.lift(objects.body_model(b).parts(b["scale"])))
    every = [q for prims in parts.values() for q in prims]
    R = np.asarray(quat_matrix(b["orientation"]))
    a = np.radians(np.arange(0.0, 180.0, 5.0))
    dirs = np.stack([np.cos(a), np.sin(a)], 1)
    best = math.inf
    for prim in parts[part]:
        if not prim.collide or _covered(prim, every):
            continue
        if prim.kind == "sphere":
            best = min(best, 2 * prim.dims[0])
            continue
        xy = (prim.points() @ R.T)[:, :2]
        proj = xy @ dirs.T
        best = min(best, float((proj.max(0) - proj.min(0)).min()))
    return best


def part_fits_stroke(b: dict, part: str, stroke_m: float) -> bool:
    """Whether a gripper of `stroke_m` could in principle close on `part`: some piece of it, with
    GRASP_MIN_MARGIN_M a side for the fingers, is within the stroke. A grasp task on a part that
    fails this is a task no method could do, so the generator never writes one."""
    return narrowest_piece_m(b, part) + 2 * GRASP_MIN_MARGIN_M <= stroke_m


def _plan_tasks(rng: np.random.Generator, labeled: list[dict], n_tasks: int | None, unseen_instructions: bool | None,
                stroke_m: float = Gripper().stroke_m) -> list[tuple[dict, grammar.Instruction, bool]]:
    """(body, instruction, unseen-phrasing) triples.

    n_tasks None: one task per (object, instructable part), so every two-part object gets tasks on
    two different parts (disjoint maps). An int: that many tasks over all (object, intent) pairs.
    A grasp intent on a part no gripper of `stroke_m` could close on (part_fits_stroke) is not
    among them: the tasks are drawn from the possible ones.
    """
    targets = [b for b in labeled if b["category"] in grammar.CATEGORY_INTENTS and b["visible_parts"]]
    pairs = []
    for b in targets:
        others = [o for o in labeled if o["instance"] != b["instance"] and not o.get("distractor")]
        by_part: dict[str, list[str]] = {}
        for intent, part in grammar.CATEGORY_INTENTS[b["category"]].items():
            if grammar.INTENTS[intent].action == "grasp" and not part_fits_stroke(b, part, stroke_m):
                continue
            if part in b["visible_parts"] and (intent != "push_toward" or others):
                by_part.setdefault(part, []).append(intent)
        if n_tasks is None:
            for part in sorted(by_part):
                opts = by_part[part]
                pairs.append((b, opts[int(rng.integers(len(opts)))], others))
        else:
            pairs += [(b, i, others) for part in sorted(by_part) for i in by_part[part]]
    if n_tasks is not None and pairs:
        order = [pairs[i] for i in rng.permutation(len(pairs))]
        pairs = [order[i % len(order)] for i in range(n_tasks)]
    out = []
    for b, intent, others in pairs:
        unseen = bool(rng.random() < 0.5) if unseen_instructions is None else unseen_instructions
        goal = others[int(rng.integers(len(others)))] if intent == "push_toward" else None
        ins = grammar.instruct(rng, b["category"], intent, unseen, goal_category=goal["category"] if goal else None, goal_object=goal["instance"] if goal else None)
        out.append((b, ins, unseen))
    return out


def generate(scene_id: str, split: str, rng: np.random.Generator, cfg: SceneConfig, *, unseen_objects: bool | None = False,
             unseen_instructions: bool | None = False, n_tasks: int | None = None, pb=None) -> tuple[dict, dict[str, bytes], dict]:
    """One scene: (scene.json dict, {file name: PNG bytes}, sim spec). Deterministic in `rng`.

    cfg.appearance "strong" restyles the spec from `appearance_rng(rng)` before anything is built:
    `rng` is consumed exactly as with "default", so the poses, masks, parts, tasks and maps are the same."""
    if cfg.appearance not in APPEARANCES:
        raise ValueError(f"appearance: expected one of {', '.join(APPEARANCES)}, found {cfg.appearance!r}")
    arng = appearance_rng(rng) if cfg.appearance == "strong" else None
    spec = sample_spec(rng, cfg, unseen_objects=unseen_objects)
    if arng is not None:
        restyle_spec(spec, arng)
    own = pb is None
    pb = pb or connect()
    try:
        uids = _place(pb, rng, spec)
        rgb, depth, seg = render(pb, spec)
        aabbs = {b["instance"]: _aabb(pb, uids[b["instance"]]) for b in spec["bodies"]}
    finally:
        if own:
            pb.disconnect()
    cam = intrinsics(spec["camera"])
    obj_ids, link_ids = decode_seg(seg)
    min_px = max(cfg.min_part_px, int(cfg.min_part_frac * cfg.width * cfg.height))
    images = {"rgb.png": encode_png(rgb, rgb=True), "depth.png": encode_png(np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16), smooth=True)}
    objects_json, labeled, part_masks = [], [], {}
    for b in spec["bodies"]:
        mask = obj_ids == uids[b["instance"]]
        if mask.sum() < min_px:
            continue
        inst = b["instance"]
        bbox, obb = mask_boxes(mask)
        parts_json, visible = {}, []
        for link, pname in b["links"].items():
            pm = mask & (link_ids == int(link))
            if not pm.any():
                continue
            fname = f"mask_{inst}_{pname}.png"
            images[fname] = encode_png(pm)
            parts_json[pname] = fname
            part_masks[(inst, pname)] = pm
            if pm.sum() >= min_px:
                visible.append(pname)
        images[f"mask_{inst}.png"] = encode_png(mask)
        aabb = aabbs[inst]
        objects_json.append({
            "id": inst, "category": b["category"], "name": f"{b['model']}#{inst}", "model": b["model"],
            "split": "unseen" if b.get("unseen") else "seen", "mask": f"mask_{inst}.png", "bbox": bbox, "obb": obb,
            "aabb_base": aabb, "parts": parts_json,
        })
        labeled.append({**b, "visible_parts": visible})
    tasks = []
    for k, (b, ins, unseen_phr) in enumerate(_plan_tasks(rng, labeled, n_tasks, unseen_instructions, cfg.grasp_stroke_m)):
        tid = f"t{k:02d}"
        pm = part_masks[(b["instance"], ins.part)]
        images[f"affordance_{tid}.png"] = encode_png(affordance_png(mask_to_affordance(pm)))
        task = {
            "id": tid, "instruction": ins.text, "action": ins.action, "target": b["instance"], "part": ins.part,
            "intent": ins.intent, "affordance": f"affordance_{tid}.png",
            "split": {"object": "unseen" if b.get("unseen") else "seen", "instruction": "unseen" if unseen_phr else "seen"},
            "template": ins.template,
        }
        if ins.action == "grasp":
            c_img, ang = mask_axis(pm)
            c3, v3 = _base_axis(b, ins.part)
            task["axis"] = {"image_center": c_img, "image_angle_deg": ang, "base_center": c3, "base_vector": v3}
        elif ins.direction is not None:
            task["goal"] = {"type": "direction", "name": ins.direction, "vector": list(grammar.DIRECTIONS[ins.direction][0])}
        else:
            g = next(o for o in labeled if o["instance"] == ins.goal_object)
            task["goal"] = {"type": "point", "point": g["frame_position"], "object": g["instance"], "pixel": _pixel(g["frame_position"], cam)}
        tasks.append(task)
    scene = {"id": scene_id, "split": split, "rgb": "rgb.png", "depth": "depth.png", "camera": cam, "objects": objects_json, "tasks": tasks, "sim": "sim.json"}
    return scene, images, spec


def _pixel(point: list[float], cam: dict) -> list[float]:
    """Where a base-frame point is in the scene's image (scene.json camera `cam`)."""
    uv = camera.project(camera.Intrinsics.from_json(cam), np.asarray(cam["cam_to_base"]), point)
    return [float(uv[0]), float(uv[1])]


def _aabb(pb, uid: int) -> list[list[float]]:
    """World axis-aligned box of a body over all its links."""
    boxes = [pb.getAABB(uid, link) for link in range(-1, pb.getNumJoints(uid))]
    lo = np.min([b[0] for b in boxes], 0)
    hi = np.max([b[1] for b in boxes], 0)
    return [[float(v) for v in lo], [float(v) for v in hi]]
