"""The simulator adapter: the same waypoints as the real robot, on any backend.

A backend (the closed-loop PyBullet evaluation provides one) implements `MotionBackend`
(deploy/robots/base.py):
    move_linear(pose: [x, y, z, rx, ry, rz]) -> None     straight-line tool motion in the base frame
    guarded_move(pose, guard) -> (reached z, touched)     the guarded approach (deploy/guarded.py)
    set_gripper(closed: bool, width: float | None = None) -> None   width: the opening when opening (None: fully)
`SimRobot.execute` runs them through `run_path`, the one path semantics, and records what it sent,
so an evaluation can log the executed path.
"""

from __future__ import annotations

from collections.abc import Sequence

from iga_jax.deploy.robots.base import MotionBackend, Waypoint, run_path


class SimRobot:
    def __init__(self, backend: MotionBackend):
        self.backend = backend
        self.log: list[dict] = []
        self.guarded: list[dict] = []

    def execute(self, path: Sequence[Waypoint]) -> None:
        self.guarded = run_path(path, self.backend, on_waypoint=lambda w: self.log.append(w.to_dict()))
