"""The simulator adapter: the same waypoints as the real robot, on any backend.

A backend (the closed-loop PyBullet evaluation provides one) implements:
    move_linear(pose: [x, y, z, rx, ry, rz]) -> None     straight-line tool motion in the base frame
    set_gripper(closed: bool, width: float | None = None) -> None   width: the opening when opening (None: fully)
`SimRobot.execute` records what it sent, so an evaluation can log the executed path.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from iga_jax.deploy.robots.base import Waypoint


class SimBackend(Protocol):
    def move_linear(self, pose: Sequence[float]) -> None: ...

    def set_gripper(self, closed: bool, width: float | None = None) -> None: ...


class SimRobot:
    def __init__(self, backend: SimBackend):
        self.backend = backend
        self.log: list[dict] = []

    def execute(self, path: Sequence[Waypoint]) -> None:
        for w in path:
            if w.gripper is not None:
                closed = w.gripper == "close"
                # A backend without widths (set_gripper(closed)) still works for fully open / closed.
                self.backend.set_gripper(closed) if w.width is None else self.backend.set_gripper(closed, w.width)
            if w.pose is not None:
                self.backend.move_linear(list(w.pose))
            self.log.append(w.to_dict())
