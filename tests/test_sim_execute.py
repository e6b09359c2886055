"""The simulated executor and the success criteria (docs/EVAL.md), on evaluation scene 1.

Scripted actions, placed from the scene's own geometry: a grasp on the instructed part succeeds,
the same grasp on another part of the same object is a failure, and a push along the instructed
direction succeeds while the reverse push fails.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from iga_jax.closedloop import execute as ex  # noqa: E402
from iga_jax.data.sim import eval_scene, reload_scene  # noqa: E402
from iga_jax.deploy.geometry import GRASP_TABLE_CLEARANCE_M  # noqa: E402
from iga_jax.deploy.robots.base import waypoints  # noqa: E402


@pytest.fixture(scope="module")
def scene1():
    sc, _, spec = eval_scene(1, tasks=20, width=320, height=240)
    return sc, spec


def _task(sc, action, part=None, goal_type=None):
    for t in sc["tasks"]:
        if t["action"] == action and (part is None or t["part"] == part) and (goal_type is None or t["goal"]["type"] == goal_type):
            cat = next(o["category"] for o in sc["objects"] if o["id"] == t["target"])
            if action == "push" or cat == "pan":
                return t
    raise AssertionError(f"scene 1 has no {action} task on {part}")


def _scripted_grasp(spec, task, part):
    """Grasp the centre of `part` (its link's box), jaws across its longer horizontal side, 2 cm below its top."""
    live = reload_scene(spec)
    lo, hi = (np.asarray(v) for v in live.p.getAABB(live.bodies[task["target"]], live.links[task["target"]][part]))
    c, ext = (lo + hi) / 2, hi - lo
    yaw = 0.0 if ext[0] < ext[1] else math.pi / 2
    out, backend = ex.execute(live, waypoints({"frame": "base", "primitive": "grasp", "position": [c[0], c[1], max(hi[2] - 0.02, 0.005)], "angle_deg": math.degrees(yaw)}), task, ex.Criteria())
    live.close()
    return out, backend


def _scripted_push(sc, spec, task, reverse=False):
    live = reload_scene(spec)
    lo, hi = (np.asarray(v) for v in next(o for o in sc["objects"] if o["id"] == task["target"])["aabb_base"])
    d = np.asarray(task["goal"]["vector"][:2], np.float64) * (-1 if reverse else 1)
    half = abs(d[0]) * (hi[0] - lo[0]) / 2 + abs(d[1]) * (hi[1] - lo[1]) / 2
    start = np.r_[(lo + hi)[:2] / 2 - d * (half + 0.02), 0.005]
    out, _ = ex.execute(live, waypoints({"frame": "base", "primitive": "push", "start": list(start), "end": list(start + np.r_[d, 0] * 0.13), "direction": list(d)}), task, ex.Criteria())
    live.close()
    return out


def test_grasp_on_instructed_part_succeeds(scene1):
    sc, spec = scene1
    t = _task(sc, "grasp", part="handle")
    out, backend = _scripted_grasp(spec, t, "handle")
    assert out.success, out.reason
    assert out.metrics["rise_after_hold_m"] >= 0.05
    assert out.metrics["first_contact_parts"] == ["handle"]
    # Real contacts: the gripper touched the pan during the close, not before it descended.
    assert {c["phase"] for c in backend.contacts if c["body"] == backend.scene.bodies[t["target"]]} <= {"descend", "close", "lift", "hold"}


def test_grasp_on_wrong_part_fails(scene1):
    sc, spec = scene1
    t = _task(sc, "grasp", part="handle")
    out, _ = _scripted_grasp(spec, t, "pan")  # the pan itself, not its handle
    assert not out.success
    assert "pan" in out.metrics["first_contact_parts"] and "handle" not in out.metrics["first_contact_parts"]
    # The criterion alone decides: with the part check off, the same outcome is judged on lift only.
    relaxed = ex.judge_grasp(reload_scene(spec), t, ex.Criteria(grasp_first_contact_on_part=False), first=[{"link": 0, "step": 1}],
                             rise_lift=0.08, rise_end=0.08, fingers={0, 1})
    assert relaxed.success


def test_push_direction_is_judged(scene1):
    sc, spec = scene1
    t = _task(sc, "push", goal_type="direction")
    good = _scripted_push(sc, spec, t)
    assert good.success, good.reason
    bad = _scripted_push(sc, spec, t, reverse=True)
    assert not bad.success
    assert bad.metrics["moved_m"] >= 0.06 and bad.metrics["angle_deg"] > 150  # it moved, the wrong way


def test_judge_push_thresholds():
    t = {"goal": {"type": "direction", "vector": [0, 1, 0]}}
    up = [0, 0, 0, 1]
    c = ex.Criteria()
    assert ex.judge_push(t, c, [0, 0, 0], up, [0.0, 0.07, 0], up, None, None).success
    assert not ex.judge_push(t, c, [0, 0, 0], up, [0.0, 0.05, 0], up, None, None).success  # too short
    assert not ex.judge_push(t, c, [0, 0, 0], up, [0.06, 0.06, 0], up, None, None).success  # 45 deg off
    tipped = [math.sin(math.radians(20)), 0, 0, math.cos(math.radians(20))]  # 40 deg about x
    assert "toppled" in ex.judge_push(t, c, [0, 0, 0], up, [0.0, 0.1, 0], tipped, None, None).reason
    g = {"goal": {"type": "point", "point": [0.3, 0, 0]}}
    goal = np.array([0.3, 0, 0])
    # 3 cm closer to the goal but only 3 cm of motion, off-axis: the "closer" rule decides.
    assert ex.judge_push(g, c, [0, 0, 0], up, [0.03, 0.0, 0], up, goal, goal).success
    assert not ex.judge_push(g, c, [0, 0, 0], up, [-0.03, 0.0, 0], up, goal, goal).success


def test_sim_gripper_is_the_robots_gripper_and_opens_to_the_commanded_width(scene1):
    """The simulated fingers and stroke come from iga_jax.gripper.Gripper (the safety file's section)."""
    from iga_jax.gripper import Gripper

    _, spec = scene1
    live = reload_scene(spec)
    try:
        g = Gripper(stroke_m=0.06, finger_thickness_m=0.01, finger_width_m=0.018, finger_length_m=0.05)
        b = ex.GripperBackend(live, gripper=g)
        lo, hi = (np.asarray(v) for v in live.p.getAABB(b.uid, 0))
        assert hi - lo == pytest.approx([0.01, 0.018, 0.05], abs=1e-3)  # the finger pad, unrotated at creation
        b.set_gripper(False, 0.03)  # before the first move the fingers take their state at once
        assert [live.p.getJointState(b.uid, j)[0] for j in (0, 1)] == pytest.approx([0.015, 0.015])
        b.set_gripper(False, 0.5)  # never past the stroke
        assert [live.p.getJointState(b.uid, j)[0] for j in (0, 1)] == pytest.approx([0.03, 0.03])
        b.set_gripper(False)  # no width: fully open
        assert live.p.getJointState(b.uid, 0)[0] == pytest.approx(0.03)
    finally:
        live.close()



def _plate_grasp(spec, motion, z_tip):
    """Pinch a flat 4 mm plate (a scissors blade: 8 x 2.4 cm, 10 g) alone on the table, jaws across
    its 2.4 cm width, fingertips `z_tip` above the table, lift 15 cm and hold 1 s. Returns (the
    plate's rise, the pads' deepest penetration into it when closed, the largest vertical component
    of their contact normals then, the fingers touching it after the hold)."""
    from iga_jax.deploy.robots.base import tool_rotvec

    live = reload_scene(spec)
    try:
        p = live.p
        for inst, uid in live.bodies.items():
            if inst != 0:
                p.removeBody(uid)  # the table alone
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.04, 0.012, 0.002])
        plate = p.createMultiBody(baseMass=0.01, baseCollisionShapeIndex=shape, basePosition=[0.5, 0.0, 0.002])
        p.changeDynamics(plate, -1, lateralFriction=0.6)
        for _ in range(60):
            p.stepSimulation()
        z0 = p.getBasePositionAndOrientation(plate)[0][2]
        b = ex.GripperBackend(live, motion)
        down = [*tool_rotvec(90.0)]  # the tool pointing down, jaws along base y
        b.set_gripper(False, 0.044)
        b.move_linear([0.5, 0.0, z_tip + 0.1, *down])
        b.move_linear([0.5, 0.0, z_tip, *down])
        b.set_gripper(True)
        pads = [c for c in p.getContactPoints(bodyA=b.uid, bodyB=plate) if c[3] in (0, 1)]
        depth = max((-c[8] for c in pads), default=0.0)
        vertical = max((abs(c[7][2]) for c in pads), default=0.0)  # 1: a pad resting on the plate's top
        b.move_linear([0.5, 0.0, z_tip + 0.15, *down])
        b.settle(1.0)
        return p.getBasePositionAndOrientation(plate)[0][2] - z0, depth, vertical, b.fingers_touching(plate)
    finally:
        live.close()


@pytest.mark.parametrize("z_tip", [0.002, GRASP_TABLE_CLEARANCE_M])
def test_rubber_pads_pinch_a_flat_part_that_rigid_pads_ride_over(scene1, z_tip):
    """docs/EVAL.md "The gripper": the pads are a rubber layer's spring-damper contact (1e5 N/m)
    with static friction, so the 40 N squeeze sinks them F/k = 40 / 1e5 = 0.4 mm (plus the
    simulator's slop) into the plate, less than the 2 mm (fingertips 2 mm up) or 3.5 mm (0.5 mm up) of its side they cover: the plate
    is lifted and held. With the simulator's rigid default (stiffness 0) they sink further, the
    contact turns vertical and they ride over the plate."""
    _, spec = scene1
    rise, depth, vertical, fingers = _plate_grasp(spec, ex.Motion(), z_tip)
    assert rise > 0.05 and fingers == {0, 1}
    assert vertical < 0.3  # the pads press on the plate's sides
    # The spring alone: 0.4 mm; pybullet adds its contact's slop (measured 1.2 mm). What matters is
    # that it stays under the 2 mm of the plate's side the pads cover at the higher fingertips.
    assert depth < 0.002
    rise_rigid, _, vertical_rigid, _ = _plate_grasp(spec, ex.Motion(pad_stiffness_n_per_m=0.0), z_tip)
    assert rise_rigid < 0.01 and vertical_rigid > 0.9  # a pad ends on top of the plate, pressing it down


def _scissors_blade_grasp(spec, blade_density: float, offset_m: float, jaw_deg: float = 90.0) -> float:
    """Pinch the model scissors (scissors_office) alone on the table across both blades, 5 cm out
    from the pivot, the jaws' centre `offset_m` off the blades' centre line (so one pad meets them
    first, as on a measured depth map), fingertips at the lowest the controller sends; lift 15 cm,
    hold 1 s. Returns the rise of the scissors."""
    import dataclasses

    from iga_jax.data.sim import objects
    from iga_jax.data.sim import scene as scene_lib
    from iga_jax.deploy.geometry import GRASP_TABLE_CLEARANCE_M as low
    from iga_jax.deploy.robots.base import tool_rotvec

    parts = objects.lift(objects.MODELS["scissors_office"].parts())
    parts = [(n, [dataclasses.replace(q, density=blade_density) for q in prims] if n == "blades" else prims) for n, prims in parts]
    live = reload_scene(spec)
    try:
        p = live.p
        for inst, uid in live.bodies.items():
            if inst != 0:
                p.removeBody(uid)
        body = {"kind": "parts", "urdf": objects.build_urdf("scissors", parts, {n: (0.5, 0.5, 0.5) for n, _ in parts}), "lateral_friction": scene_lib.OBJECT_FRICTION,
                "position": [0.5, 0.0, 0.001]}
        uid = scene_lib._load_body(p, body, "")
        for _ in range(120):
            p.stepSimulation()
        z0 = p.getBasePositionAndOrientation(uid)[0][2]
        b = ex.GripperBackend(live)
        down = [*tool_rotvec(jaw_deg)]  # 90: jaws along base y, across the blades
        x, y = 0.55, offset_m
        b.set_gripper(False, 0.044)  # the blades' 2.4 cm there + 1 cm a side
        b.move_linear([x, y, low + 0.1, *down])
        b.move_linear([x, y, low, *down])
        b.set_gripper(True)
        b.move_linear([x, y, low + 0.15, *down])
        b.settle(1.0)
        return p.getBasePositionAndOrientation(uid)[0][2] - z0
    finally:
        live.close()


def test_steel_scissors_blades_are_lifted_where_light_ones_tip_under_a_pad(scene1):
    """docs/EVAL.md "Where the ground-truth map still fails": blades are steel (7.8 g/cm^3: the
    scissors weigh 80 g, as real ones do). At the generator's old 0.6 g/cm^3 (13 g) the first pad's
    40 N squeeze tipped the blades and the other fingertip closed over them."""
    from iga_jax.data.sim import objects

    _, spec = scene1
    # The jaw axis 8 deg off the blades' normal (the map rule's 36 directions, the blades' own 7 deg
    # splay), its centre on or 6 mm off their centre line: the steel blades rise with the lift (15 cm).
    tries = [(jaw, off) for jaw in (82.0, 98.0) for off in (0.0, 0.006)]
    for jaw, off in tries:
        assert _scissors_blade_grasp(spec, objects.STEEL_DENSITY, off, jaw) == pytest.approx(0.15, abs=0.01), (jaw, off)
    assert min(_scissors_blade_grasp(spec, objects.DENSITY, off, jaw) for jaw, off in tries) < 0.05
