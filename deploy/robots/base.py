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

from iga_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Waypoint:
    name: str  # pre_grasp | descend | close | lift | pre_push | push_start | push_end | retreat | open
    pose: tuple[float, ...] | None  # [x, y, z, rx, ry, rz], or None for a gripper-only step
    gripper: str | None = None  # "open" | "close" | None (no change)
    width: float | None = None  # with "open": the opening between the finger pads, metres (None: fully open)

    def to_dict(self) -> dict[str, Any]:
        d = {"name": self.name, "pose": None if self.pose is None else [round(x, 6) for x in self.pose], "gripper": self.gripper}
        if self.width is not None:
            d["width"] = round(self.width, 6)
        return d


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
    if action["primitive"] == "grasp":
        x, y, z = action["position"]
        r = tool_rotvec(action["angle_deg"])
        return [
            Waypoint("open", None, "open", action.get("opening_m")),
            Waypoint("pre_grasp", (x, y, z + approach, *r)),
            Waypoint("descend", (x, y, z, *r)),
            Waypoint("close", None, "close"),
            Waypoint("lift", (x, y, z + lift, *r)),
        ]
    s, e, d = action["start"], action["end"], action["direction"]
    # The closed jaws' flat side faces the push: jaw axis perpendicular to the direction.
    r = tool_rotvec(math.degrees(math.atan2(d[1], d[0])) + 90.0)
    return [
        Waypoint("close", None, "close"),
        Waypoint("pre_push", (s[0], s[1], s[2] + approach, *r)),
        Waypoint("push_start", (s[0], s[1], s[2], *r)),
        Waypoint("push_end", (e[0], e[1], e[2], *r)),
        Waypoint("retreat", (e[0], e[1], e[2] + approach, *r)),
    ]


class Robot(Protocol):
    def execute(self, path: Sequence[Waypoint]) -> None: ...
