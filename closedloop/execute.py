"""Executing actions in a reloaded scene, and judging them: a floating parallel-jaw gripper.

The gripper is a small multibody (a palm and two prismatic fingers) held by a fixed constraint
that is moved every step (`changeConstraint`), so it is driven like a Cartesian robot: it pushes
and lifts objects through real contacts and friction, nothing is teleported once it has made
contact. (The Franka Panda with IK was slower and added no information about the affordance.)

`GripperBackend` implements the robots' motion interface (`deploy/robots/base.py` MotionBackend):
`move_linear(pose)` with pose = [x, y, z, rx, ry, rz] (base frame, the tool pointing down, jaws
along the tool x axis), `guarded_move(pose, guard)` (descend until the fingers feel the guard's
force or reach its `until_z`, as the UR5 adapter does on the arm) and `set_gripper(closed, width)`.
The tool point is the bottom of the fingertips. A motion commanded below the table is a protective
stop (`ProtectiveStop`): the task fails with that reason, as it would on an arm with a safety plane.
While it moves, every contact of the fingers with a scene body is logged, so the judge can say
which part of which object was touched first.

`judge_grasp` and `judge_push` are the success criteria of docs/EVAL.md; their thresholds are the
fields of `Criteria` (overridable on the command line as `criteria.<field>=value`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from iga_jax.data.sim.scene import LiveScene, quat_up, quat_yaw
from iga_jax.deploy.robots.base import ProtectiveStop, run_path
from iga_jax.gripper import Gripper

PALM_HALF_Y, PALM_HALF_Z = 0.012, 0.01  # the palm's size across the jaw axis and its thickness
# The table's top in the base frame (data/sim/scene.py). A plain move whose fingertips are commanded
# below it is a protective stop; only a guarded move may aim lower, and the table's contact stops it.
TABLE_TOP_Z = 0.0
APPEAR_ABOVE_M = 0.08  # the gripper appears this far above its first waypoint (pre-grasp / pre-push, already 10 cm up)


@dataclasses.dataclass(frozen=True)
class Criteria:
    """Success thresholds (docs/EVAL.md). Every field is a command-line override `criteria.<field>=v`."""

    grasp_lift_m: float = 0.05  # the object's centre must rise this much ...
    grasp_hold_s: float = 1.0  # ... and stay that high, held by both fingers, for this long
    grasp_first_contact_on_part: bool = True  # the gripper's first touch of the target is on the instructed part
    push_min_move_m: float = 0.06  # the centre moves at least this far ...
    push_max_angle_deg: float = 30.0  # ... within this angle of the instructed direction
    push_closer_min_m: float = 0.02  # or (goal = an object) ends at least this much closer to it
    topple_deg: float = 30.0  # a pushed object whose up axis tilts more than this has toppled
    # The push's own geometry (height above the table, start behind the object, 13 cm line) is the
    # controller's (deploy/geometry/push.py plan_push), not the judge's: the executor replays the action.


@dataclasses.dataclass(frozen=True)
class Motion:
    """How the gripper moves (sim seconds): speeds, gripper timing and force, and its pads' contact."""

    speed_mps: float = 0.3  # Cartesian speed of move_linear
    close_s: float = 0.6  # time given to the fingers to close
    open_s: float = 0.3
    settle_s: float = 0.1  # after each motion
    finger_force_n: float = 40.0
    finger_speed_mps: float = 0.15
    hold_force_n: float = 400.0  # the constraint's strength
    # The pads are rubber, not rigid (docs/EVAL.md "The gripper"): a spring-damper contact. A
    # rubber layer (E ~ 3 MPa, 3 mm thick) on a 4 mm x 2 cm contact is ~1e5 N/m, so the 40 N squeeze
    # sinks it 0.4 mm; damping ~ critical for a 10 g part (2 sqrt(k m) = 63 N s/m). With the default
    # rigid contact the pads sank 3-6 mm into a thin part and rode over it.
    pad_stiffness_n_per_m: float = 1e5  # 0: the simulator's default rigid contact
    pad_damping_n_s_per_m: float = 50.0


def pose_yaw(pose: Sequence[float]) -> float:
    """The jaw axis (tool x) of a downward pose [x, y, z, rx, ry, rz], as a yaw about base z."""
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(pose[3:6], np.float64).reshape(3, 1))
    return math.atan2(R[1, 0], R[0, 0])


class GripperBackend:
    """A floating two-finger gripper in `scene` (see the module docstring)."""

    def __init__(self, scene: LiveScene, motion: Motion | None = None, gripper: Gripper | None = None):
        self.scene, self.p, self.motion = scene, scene.p, motion or Motion()
        # The fingers and the stroke are the robot's gripper (iga_jax/gripper.py, the safety file's
        # `gripper` section): what the grasp rule plans for is what closes here.
        self.gripper = gripper or Gripper()
        g = self.gripper
        self.finger_half = (g.finger_thickness_m / 2, g.finger_width_m / 2, g.finger_length_m / 2)
        self.max_half_opening = g.stroke_m / 2
        self.palm_half = (g.stroke_m / 2 + g.finger_thickness_m, PALM_HALF_Y, PALM_HALF_Z)
        self.dt = float(scene.spec["time_step"])
        self.uid = self._build()
        self.cid = None
        self.target = None  # (tcp position [3], yaw)
        self.step_count = 0
        self.phase = "idle"
        self.contacts: list[dict] = []  # {step, phase, body, link, finger, force}, first touch of each (body, link, finger)
        self._seen: set[tuple[int, int, int]] = set()
        self.gripper_closed = False
        self.on_step = None  # called with the backend after every step (a --rerun recording samples the motion)
        self.contact_force = 0.0
        self.guarded: list[dict] = []  # what each guarded move did (deploy/robots/base.py run_path)

    # ---- construction

    def _build(self) -> int:
        p = self.p
        PALM_HALF, FINGER_HALF = self.palm_half, self.finger_half
        palm = p.createCollisionShape(p.GEOM_BOX, halfExtents=PALM_HALF)
        finger = p.createCollisionShape(p.GEOM_BOX, halfExtents=FINGER_HALF)
        palm_v = p.createVisualShape(p.GEOM_BOX, halfExtents=PALM_HALF, rgbaColor=[0.3, 0.3, 0.35, 1])
        finger_v = p.createVisualShape(p.GEOM_BOX, halfExtents=FINGER_HALF, rgbaColor=[0.8, 0.8, 0.85, 1])
        dz = -(PALM_HALF[2] + FINGER_HALF[2])
        uid = p.createMultiBody(
            baseMass=0.5, baseCollisionShapeIndex=palm, baseVisualShapeIndex=palm_v, basePosition=[0, 0, 2.0],
            linkMasses=[0.05, 0.05], linkCollisionShapeIndices=[finger, finger], linkVisualShapeIndices=[finger_v, finger_v],
            linkPositions=[[-FINGER_HALF[0], 0, dz], [FINGER_HALF[0], 0, dz]], linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, 0]] * 2, linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 0], linkJointTypes=[p.JOINT_PRISMATIC] * 2, linkJointAxis=[[-1, 0, 0], [1, 0, 0]],
        )
        for link in (-1, 0, 1):
            # High finger friction holds the object; spinning friction stops handle grasps swinging.
            p.changeDynamics(uid, link, lateralFriction=1.2, spinningFriction=0.02, rollingFriction=0.0)
        for j in (0, 1):
            if self.motion.pad_stiffness_n_per_m > 0:  # 0: the simulator's rigid contact (before; tests compare)
                # Rubber pads: a compliant contact, and static friction that holds without creeping
                # (pybullet's friction anchor; without it a held part drifts out of a 2 mm contact).
                p.changeDynamics(uid, j, contactStiffness=self.motion.pad_stiffness_n_per_m, contactDamping=self.motion.pad_damping_n_s_per_m,
                                 frictionAnchor=1)
            p.resetJointState(uid, j, self.max_half_opening)
        return uid

    def _palm_position(self, tcp: np.ndarray) -> list[float]:
        return [float(tcp[0]), float(tcp[1]), float(tcp[2] + 2 * self.finger_half[2] + self.palm_half[2])]

    def _place(self, tcp: np.ndarray, yaw: float) -> None:
        """Put the gripper somewhere before it has touched anything (the only teleport)."""
        p = self.p
        p.resetBasePositionAndOrientation(self.uid, self._palm_position(tcp), quat_yaw(yaw))
        p.resetBaseVelocity(self.uid, [0, 0, 0], [0, 0, 0])
        if self.cid is None:
            self.cid = p.createConstraint(self.uid, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], self._palm_position(tcp), childFrameOrientation=quat_yaw(yaw))
        self.target = (np.asarray(tcp, np.float64), yaw)
        self._drive_constraint()

    def _drive_constraint(self) -> None:
        tcp, yaw = self.target
        self.p.changeConstraint(self.cid, self._palm_position(tcp), quat_yaw(yaw), maxForce=self.motion.hold_force_n)

    # ---- stepping

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.p.stepSimulation()
            self.step_count += 1
            self._log_contacts()
            if self.on_step is not None:
                self.on_step(self)

    def _log_contacts(self) -> None:
        force = 0.0
        for c in self.p.getContactPoints(bodyA=self.uid):
            body, link, finger = int(c[2]), int(c[4]), int(c[3])
            force += float(c[9])
            if body == self.scene.bodies[0]:
                continue  # the table
            key = (body, link, finger)
            if key in self._seen:
                continue
            self._seen.add(key)
            self.contacts.append({"step": self.step_count, "phase": self.phase, "body": body, "link": link, "finger": finger, "force": float(c[9])})
        self.contact_force = force  # the normal force on the gripper from everything it touches, the table included

    def settle(self, seconds: float) -> None:
        self.step(max(1, round(seconds / self.dt)))

    # ---- the sim adapter's backend interface

    def move_linear(self, pose: Sequence[float]) -> None:
        tcp = np.asarray(pose[:3], np.float64)
        if tcp[2] < TABLE_TOP_Z:
            raise ProtectiveStop(f"protective stop: {self.phase} commanded the fingertips to z = {tcp[2] * 1000:.1f} mm, "
                                 f"below the table (z = {TABLE_TOP_Z * 1000:.1f} mm)")
        self._travel(tcp, pose_yaw(pose), self.motion.speed_mps)
        self.settle(self.motion.settle_s)

    def guarded_move(self, pose: Sequence[float], guard: dict) -> tuple[float, bool]:
        """Descend toward (x, y, guard["until_z"]) at guard["speed_mps"]; stop where the contact force on
        the gripper reaches guard["force_n"] (the table, the part or a neighbour alike) and hold there.
        Returns (the fingertips' reached height, whether they touched)."""
        tcp = np.array([pose[0], pose[1], float(guard["until_z"])], np.float64)
        touched = self._travel(tcp, pose_yaw(pose), float(guard["speed_mps"]), stop_force=float(guard["force_n"]))
        if touched:  # hold where it touched rather than keep pressing toward until_z
            self.target = (self._tcp_actual(), self.target[1])
            self._drive_constraint()
        self.settle(self.motion.settle_s)
        return float(self._tcp_actual()[2]), touched

    def _travel(self, tcp: np.ndarray, yaw: float, speed: float, stop_force: float | None = None) -> bool:
        """Move the constraint's target in a straight line at `speed`; True when stopped by contact force."""
        if self.target is None:
            self._place(np.array([tcp[0], tcp[1], tcp[2] + APPEAR_ABOVE_M]), yaw)
            self.settle(0.05)
        start, yaw0 = self.target
        dist = float(np.linalg.norm(tcp - start))
        dyaw = (yaw - yaw0 + math.pi) % (2 * math.pi) - math.pi
        n = max(1, math.ceil(max(dist / speed, abs(dyaw) / 2.0) / self.dt))
        for i in range(1, n + 1):
            a = i / n
            self.target = (start + a * (tcp - start), yaw0 + a * dyaw)
            self._drive_constraint()
            self.step()
            if stop_force is not None and self.contact_force >= stop_force:
                return True
        return False

    def _tcp_actual(self) -> np.ndarray:
        """Where the fingertips are (not where the constraint pulls them)."""
        pos, _ = self.p.getBasePositionAndOrientation(self.uid)
        return np.array([pos[0], pos[1], pos[2] - 2 * self.finger_half[2] - self.palm_half[2]], np.float64)

    def set_gripper(self, closed: bool, width: float | None = None) -> None:
        """Close, or open to `width` between the pads (None: the full stroke; capped by it)."""
        self.gripper_closed = closed
        goal = 0.0 if closed else (self.max_half_opening if width is None else min(self.max_half_opening, max(0.0, width / 2)))
        for j in (0, 1):
            self.p.setJointMotorControl2(self.uid, j, self.p.POSITION_CONTROL, targetPosition=goal, force=self.motion.finger_force_n, maxVelocity=self.motion.finger_speed_mps)
        if self.target is not None:  # before the first move the fingers just take their state
            self.settle(self.motion.close_s if closed else self.motion.open_s)
        else:
            for j in (0, 1):
                self.p.resetJointState(self.uid, j, goal)

    # ---- queries

    def fingers_touching(self, body: int) -> set[int]:
        return {int(c[3]) for c in self.p.getContactPoints(bodyA=self.uid, bodyB=body) if int(c[3]) in (0, 1)}

    def remove(self) -> None:
        if self.cid is not None:
            self.p.removeConstraint(self.cid)
        self.p.removeBody(self.uid)


@dataclasses.dataclass
class Outcome:
    success: bool
    reason: str  # why it failed, or what succeeded
    metrics: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"success": self.success, "reason": self.reason, "metrics": self.metrics}


def _first_contact(backend: GripperBackend, body: int) -> list[dict]:
    """The contacts with `body` at the first step the gripper touched it."""
    hits = [c for c in backend.contacts if c["body"] == body]
    if not hits:
        return []
    s = min(c["step"] for c in hits)
    return [c for c in hits if c["step"] == s]


def _replay(backend: GripperBackend, path: Sequence[Any]) -> None:
    """Run the waypoints as a robot runs them (deploy/robots/base.py run_path), each contact logged under
    its name; what the guarded moves did goes to `backend.guarded`. A protective stop propagates."""

    def phase(w) -> None:
        backend.phase = w.name

    backend.guarded = run_path(path, backend, on_waypoint=phase)


def _stopped(backend: GripperBackend, e: ProtectiveStop) -> Outcome:
    return Outcome(False, str(e), {"protective_stop": backend.phase, "guarded": backend.guarded})


def execute_grasp(scene: LiveScene, backend: GripperBackend, path: Sequence[Any], task: dict, crit: Criteria) -> Outcome:
    """Run a grasp's waypoints (open, pre_grasp, descend, close, lift), hold, and judge it."""
    inst = int(task["target"])
    body = scene.bodies[inst]
    z0 = scene.pose(inst)[0][2]
    try:
        _replay(backend, path)
    except ProtectiveStop as e:
        return _stopped(backend, e)
    backend.phase = "hold"
    z_lift = scene.pose(inst)[0][2]
    backend.settle(crit.grasp_hold_s)
    z_end = scene.pose(inst)[0][2]
    out = judge_grasp(scene, task, crit, first=_first_contact(backend, body), rise_lift=z_lift - z0, rise_end=z_end - z0, fingers=backend.fingers_touching(body))
    out.metrics["guarded"] = backend.guarded
    return out


def judge_grasp(scene: LiveScene, task: dict, crit: Criteria, *, first: list[dict], rise_lift: float, rise_end: float, fingers: set[int]) -> Outcome:
    inst = int(task["target"])
    names = {v: k for k, v in scene.links[inst].items()}
    first_parts = sorted({names.get(c["link"], f"link{c['link']}") for c in first})
    m = {"rise_at_lift_m": round(rise_lift, 4), "rise_after_hold_m": round(rise_end, 4), "fingers_on_object": sorted(fingers), "first_contact_parts": first_parts, "instructed_part": task["part"]}
    if not first:
        return Outcome(False, "never touched the target", m)
    if crit.grasp_first_contact_on_part and task["part"] not in first_parts:
        return Outcome(False, f"first contact on {'+'.join(first_parts)}, not the {task['part']}", m)
    if rise_lift < crit.grasp_lift_m or rise_end < crit.grasp_lift_m:
        return Outcome(False, f"lifted {max(rise_lift, 0) * 100:.1f} cm then {max(rise_end, 0) * 100:.1f} cm after the hold (< {crit.grasp_lift_m * 100:.0f} cm)", m)
    if len(fingers) < 2:
        return Outcome(False, "not held by both fingers after the hold", m)
    return Outcome(True, f"lifted {rise_end * 100:.1f} cm by the {task['part']}", m)


def execute_push(scene: LiveScene, backend: GripperBackend, path: Sequence[Any], task: dict, crit: Criteria) -> Outcome:
    inst = int(task["target"])
    p0, q0 = scene.pose(inst)
    goal0 = _goal_position(scene, task)
    try:
        _replay(backend, path)
    except ProtectiveStop as e:
        return _stopped(backend, e)
    backend.phase = "after"
    backend.settle(0.3)  # let it come to rest before judging
    p1, q1 = scene.pose(inst)
    goal1 = _goal_position(scene, task)
    out = judge_push(task, crit, p0, q0, p1, q1, goal0, goal1, touched=any(c["body"] == scene.bodies[inst] for c in backend.contacts))
    out.metrics["guarded"] = backend.guarded
    return out


def _goal_position(scene: LiveScene, task: dict) -> np.ndarray | None:
    g = task.get("goal") or {}
    if g.get("type") == "point" and g.get("object") in scene.bodies:
        return np.asarray(scene.pose(int(g["object"]))[0], np.float64)
    if g.get("type") == "point":
        return np.asarray(g["point"], np.float64)
    return None


def instructed_direction(task: dict, p0: Sequence[float], goal0: np.ndarray | None) -> np.ndarray:
    """Unit 2-D base-frame direction a push should move the object: the named direction, or toward the goal."""
    g = task["goal"]
    d = np.asarray(g["vector"][:2], np.float64) if g["type"] == "direction" else np.asarray(goal0[:2] - np.asarray(p0[:2]), np.float64)
    return d / max(float(np.linalg.norm(d)), 1e-9)


def judge_push(task: dict, crit: Criteria, p0, q0, p1, q1, goal0, goal1, touched: bool = True) -> Outcome:
    move = np.asarray(p1[:2], np.float64) - np.asarray(p0[:2], np.float64)
    dist = float(np.linalg.norm(move))
    want = instructed_direction(task, p0, goal0)
    ang = math.degrees(math.acos(float(np.clip(move @ want / max(dist, 1e-9), -1, 1)))) if dist > 1e-6 else 180.0
    tilt = math.degrees(math.acos(float(np.clip(quat_up(q0) @ quat_up(q1), -1, 1))))
    m = {"moved_m": round(dist, 4), "angle_deg": round(ang, 1), "tilt_deg": round(tilt, 1), "touched": touched}
    closer = None
    if goal0 is not None:
        closer = float(np.linalg.norm(np.asarray(p0[:2]) - goal0[:2]) - np.linalg.norm(np.asarray(p1[:2]) - goal1[:2]))
        m["closer_m"] = round(closer, 4)
    if tilt > crit.topple_deg:
        return Outcome(False, f"toppled (tilted {tilt:.0f} deg)", m)
    if dist >= crit.push_min_move_m and ang <= crit.push_max_angle_deg:
        return Outcome(True, f"moved {dist * 100:.1f} cm at {ang:.0f} deg from the instructed direction", m)
    if closer is not None and closer >= crit.push_closer_min_m:
        return Outcome(True, f"ended {closer * 100:.1f} cm closer to the goal object", m)
    if dist < crit.push_min_move_m:
        return Outcome(False, f"moved only {dist * 100:.1f} cm (< {crit.push_min_move_m * 100:.0f} cm)", m)
    return Outcome(False, f"moved {dist * 100:.1f} cm but {ang:.0f} deg off the instructed direction (> {crit.push_max_angle_deg:.0f})", m)


def execute(scene: LiveScene, path: Sequence[Any], task: dict, crit: Criteria, motion: Motion | None = None,
            gripper: Gripper | None = None, on_step=None) -> tuple[Outcome, GripperBackend]:
    """Build a gripper in `scene`, run the waypoints of `task` (grasp or push), judge. The scene is consumed.
    `on_step(backend)` runs after every simulation step (GripperBackend.on_step)."""
    backend = GripperBackend(scene, motion, gripper)
    backend.on_step = on_step
    run = execute_grasp if task["action"] == "grasp" else execute_push
    return run(scene, backend, path, task, crit), backend
