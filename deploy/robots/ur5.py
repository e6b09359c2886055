"""UR5 (any e-Series/CB3 UR) through ur-rtde: `pip install 'iga-jax[robot]'`.

Every move is a moveL in the base frame. The gripper is driven by one standard digital output
(the usual wiring for pneumatic and simple electric grippers); set `gripper_output`. With
`dry_run=True` the waypoints are printed and nothing connects to the robot.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence

from iga_jax.deploy.robots.base import Waypoint

from iga_jax.errors import ConfigError, IgaError


class UR5:
    def __init__(
        self,
        host: str | None = None,
        *,
        speed: float = 0.1,
        acceleration: float = 0.3,
        gripper_output: int = 0,
        gripper_wait_s: float = 0.6,
        dry_run: bool = False,
        stream=None,
    ):
        if not dry_run and not host:
            raise ConfigError("--robot ur5 needs --robot-host (or --dry-run to print the waypoints)")
        self.host, self.speed, self.acc = host, speed, acceleration
        self.gripper_output, self.gripper_wait_s = gripper_output, gripper_wait_s
        self.dry_run = dry_run
        self.stream = stream or sys.stdout

    def execute(self, path: Sequence[Waypoint]) -> None:
        if self.dry_run:
            for w in path:
                self.stream.write(json.dumps({"robot": "ur5", "dry_run": True, **w.to_dict(), "speed": self.speed, "acceleration": self.acc}) + "\n")
            return
        try:
            import rtde_control
            import rtde_io
        except ImportError:
            raise ConfigError("the ur5 adapter needs ur-rtde: pip install 'iga-jax[robot]'") from None
        ctrl = rtde_control.RTDEControlInterface(self.host)
        io = rtde_io.RTDEIOInterface(self.host)
        try:
            for w in path:
                if w.gripper is not None:
                    io.setStandardDigitalOut(self.gripper_output, w.gripper == "close")
                    time.sleep(self.gripper_wait_s)
                if w.pose is not None and not ctrl.moveL(list(w.pose), self.speed, self.acc):
                    raise IgaError(f"ur5 {self.host}: moveL to {w.name} {list(w.pose)} was rejected", exit_code=15)
        finally:
            ctrl.stopScript()
            ctrl.disconnect()
            io.disconnect()
