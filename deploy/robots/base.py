"""Action -> Cartesian waypoints for a top-down parallel-jaw gripper, and the Robot interface.

Poses are [x, y, z, rx, ry, rz]: base-frame metres and an axis-angle rotation vector (the
UR convention). The tool points straight down (tool z = base -z); the jaws close along the
tool x axis, which is turned by the grasp angle theta about the base z axis.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Protocol

import cv2
import numpy as np

from iga_jax.errors import ConfigError, IgaError


@dataclasses.dataclass(frozen=True)
class Waypoint:
    name: str  # pre_grasp | descend | close | lift | pre_push | push_start | push_end | retreat | open
    pose: tuple[float, ...] | None  # [x, y, z, rx, ry, rz], or None for a gripper-only step
    gripper: str | None = None  # "open" | "close" | None (no change)
    width: float | None = None  # with "open": the opening between the finger pads, metres (None: fully open)
    # A guarded move (deploy/guarded.py): descend from where the tool is toward `pose` until contact
    # or the record's `until_z`, at its speed and force. None: a plain moveL.
    guard: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = {"name": self.name, "pose": None if self.pose is None else [round(x, 6) for x in self.pose], "gripper": self.gripper}
        if self.width is not None:
            d["width"] = round(self.width, 6)
        if self.guard is not None:
            d["guard"] = dict(self.guard)
        return d


class ProtectiveStop(IgaError):
    """A motion the arm refuses: the fingertips commanded below the table (a real arm's safety plane).
    The task fails with this reason; nothing is clamped."""

    def __init__(self, message: str):
        super().__init__(message, exit_code=15)


class MotionBackend(Protocol):
    """What `run_path` drives: the simulated gripper (closedloop/execute.py) or the UR5 adapter."""

    def move_linear(self, pose: Sequence[float]) -> None: ...

    def guarded_move(self, pose: Sequence[float], guard: dict[str, Any]) -> tuple[float, bool]:
        """Descend toward `pose` (x, y, rotation; z ends at guard["until_z"]) at guard["speed_mps"],
        stopping when the contact force reaches guard["force_n"]: (reached fingertip z, touched)."""
        ...

    def set_gripper(self, closed: bool, width: float | None = None) -> None: ...


def run_path(path: Sequence[Waypoint], backend: MotionBackend, on_waypoint=None) -> list[dict[str, Any]]:
    """Carry out waypoints the one way every executor does (simulation and robot alike).

    A guarded waypoint descends until contact or its `until_z`; after a touch with `back_off_m`
    (a push) the tool rises that far above the touch, and every later pose is shifted by the
    touch's offset from the plan (the push line runs at the measured height). Returns what each
    guarded move did: {name, reached_z, touched, shift_m}.
    """
    shift = 0.0
    done = []
    for w in path:
        if on_waypoint is not None:
            on_waypoint(w)
        if w.gripper is not None:
            closed = w.gripper == "close"
            # A backend without widths (set_gripper(closed)) still works for fully open / closed.
            backend.set_gripper(closed) if w.width is None else backend.set_gripper(closed, w.width)
        if w.pose is None:
            continue
        pose = list(w.pose)
        if w.guard is None:
            pose[2] += shift
            backend.move_linear(pose)
            continue
        reached, touched = backend.guarded_move(pose, w.guard)
        back = float(w.guard.get("back_off_m", 0.0))
        if touched and back > 0:
            backend.move_linear([pose[0], pose[1], reached + back, *pose[3:]])
            shift = reached + back - float(w.guard["target_z"])
        elif not touched:
            shift = reached - float(w.guard["target_z"]) if back > 0 else 0.0
        done.append({"name": w.name, "reached_z": round(float(reached), 5), "touched": bool(touched), "shift_m": round(shift, 5)})
    return done


def tool_rotvec(yaw_deg: float) -> tuple[float, float, float]:
    """Rotation vector of a downward-pointing tool turned by `yaw_deg` about the base z axis."""
    yaw = math.radians(yaw_deg)
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    rx_pi = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x: tool z points down
    rvec, _ = cv2.Rodrigues(rz @ rx_pi)
    return tuple(float(x) for x in rvec.ravel())


def waypoints(action: dict[str, Any], approach: float = 0.10, lift: float = 0.15) -> list[Waypoint]:
    """The motion for a 3-D action: open (to the action's `opening_m`), pre-grasp, descend, close, lift;
    or a straight moveL push: down at the action's approach point (`start`), along the line to `end`.
    The push's geometry (approach behind the object, contact, line) is the controller's: this only replays it."""
    if action.get("frame") != "base":
        raise ConfigError("a robot needs a 3-D action in the base frame (give --depth and --camera)")
    g = action.get("guarded")  # the controller's guarded approach (deploy/guarded.py); absent: plain moveL
    if action["primitive"] == "grasp":
        x, y, z = action["position"]
        r = tool_rotvec(action["angle_deg"])
        return [
            Waypoint("open", None, "open", action.get("opening_m")),
            Waypoint("pre_grasp", (x, y, z + approach, *r)),
            *_guard_start(x, y, r, g),
            Waypoint("descend", (x, y, z, *r), guard=g),
            Waypoint("close", None, "close"),
            Waypoint("lift", (x, y, z + lift, *r)),
        ]
    s, e, d = action["start"], action["end"], action["direction"]
    # The closed jaws' flat side faces the push: jaw axis perpendicular to the direction.
    r = tool_rotvec(math.degrees(math.atan2(d[1], d[0])) + 90.0)
    return [
        Waypoint("close", None, "close"),
        Waypoint("pre_push", (s[0], s[1], s[2] + approach, *r)),
        *_guard_start(s[0], s[1], r, g),
        Waypoint("push_start", (s[0], s[1], s[2], *r), guard=g),
        Waypoint("push_end", (e[0], e[1], e[2], *r)),
        Waypoint("retreat", (e[0], e[1], e[2] + approach, *r)),
    ]


def _guard_start(x: float, y: float, r, g: dict[str, Any] | None) -> list[Waypoint]:
    """The fast moveL down to where the guarded part of the approach begins."""
    return [] if g is None else [Waypoint("guard_start", (x, y, float(g["from_z"]), *r))]


class Robot(Protocol):
    def execute(self, path: Sequence[Waypoint]) -> None: ...
