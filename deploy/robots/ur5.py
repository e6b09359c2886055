"""UR5 (any e-Series/CB3 UR) through ur-rtde: `pip install 'iga-jax[robot]'`.

The path is run by `run_path` (deploy/robots/base.py), the same semantics as the simulated
executor. Plain moves are `moveL` in the base frame. The guarded approach (deploy/guarded.py) is
an asynchronous `moveL` down to the guard's `until_z` at its speed, watched every control cycle
(`initPeriod`/`waitPeriod`, 500 Hz): it is stopped (`stopL`) as soon as the arm reports a tool
contact in the descent direction (`toolContact`) or the TCP force has changed by the guard's
`force_n` since `zeroFtSensor`; otherwise it ends at `until_z` (`getAsyncOperationProgress() < 0`).
A push then backs off above the touch and runs its line at the measured height.

The gripper is the safety file's `robot.gripper_driver` (deploy/robots/drivers.py): a digital
output (opens fully), a Robotiq 2F through its URCap socket, or a width callback (both open to
the planned width). With `dry_run=True` the waypoints are printed and nothing connects.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from typing import Any

from iga_jax.deploy.robots.base import Waypoint, run_path
from iga_jax.deploy.robots.drivers import RobotConfig, make_gripper_driver
from iga_jax.errors import ConfigError, IgaError

CONTROL_HZ = 500.0  # ur-rtde's default control frequency (initPeriod/waitPeriod)
DOWN = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0]  # the descent direction, for toolContact
STOP_DECEL = 3.0  # m/s^2: stopL's deceleration on contact (at 0.05 m/s: under 1 mm of travel)


class UR5:
    def __init__(self, host: str | None = None, *, config: RobotConfig | None = None, stroke_m: float = 0.085,
                 dry_run: bool = False, stream=None):
        if not dry_run and not host:
            raise ConfigError("--robot ur5 needs --robot-host (or --dry-run to print the waypoints)")
        self.host, self.cfg, self.stroke_m = host, config or RobotConfig(), stroke_m
        self.dry_run = dry_run
        self.stream = stream or sys.stdout
        self.guarded: list[dict] = []  # what each guarded move did, after execute

    def execute(self, path: Sequence[Waypoint]) -> None:
        if self.dry_run:
            for w in path:
                self.stream.write(json.dumps({"robot": "ur5", "dry_run": True, **w.to_dict(), "speed": self.cfg.speed_mps,
                                              "acceleration": self.cfg.acceleration, "gripper_driver": self.cfg.gripper_driver["type"]}) + "\n")
            return
        try:
            import rtde_control
            import rtde_receive
        except ImportError:
            raise ConfigError("the ur5 adapter needs ur-rtde: pip install 'iga-jax[robot]'") from None
        ctrl = rtde_control.RTDEControlInterface(self.host)
        recv = rtde_receive.RTDEReceiveInterface(self.host)
        opened: list[Any] = []

        def io_factory(host):
            import rtde_io

            opened.append(rtde_io.RTDEIOInterface(host))
            return opened[-1]

        def socket_factory(addr):
            import socket

            opened.append(socket.create_connection(addr, timeout=2.0))
            return opened[-1]

        try:
            gripper = make_gripper_driver(self.cfg.gripper_driver, host=self.host, stroke_m=self.stroke_m, io_factory=io_factory,
                                          socket_factory=socket_factory)
            self.guarded = run_path(path, _Arm(self.host, ctrl, recv, gripper, self.cfg))
        finally:
            ctrl.stopScript()
            ctrl.disconnect()
            recv.disconnect()
            for x in opened:
                (x.disconnect if hasattr(x, "disconnect") else x.close)()


class _Arm:
    """The MotionBackend of deploy/robots/base.py on ur-rtde's interfaces."""

    def __init__(self, host, ctrl, recv, gripper, cfg: RobotConfig):
        self.host, self.ctrl, self.recv, self.gripper, self.cfg = host, ctrl, recv, gripper, cfg

    def move_linear(self, pose: Sequence[float]) -> None:
        if not self.ctrl.moveL(list(pose), self.cfg.speed_mps, self.cfg.acceleration):
            raise IgaError(f"ur5 {self.host}: moveL to {list(pose)} was rejected", exit_code=15)

    def set_gripper(self, closed: bool, width: float | None = None) -> None:
        self.gripper.set(closed, width)

    def guarded_move(self, pose: Sequence[float], guard: dict) -> tuple[float, bool]:
        target = [float(pose[0]), float(pose[1]), float(guard["until_z"]), *[float(x) for x in pose[3:6]]]
        start = self.recv.getActualTCPPose()
        speed, force = float(guard["speed_mps"]), float(guard["force_n"])
        self.ctrl.zeroFtSensor()
        f0 = self.recv.getActualTCPForce()
        if not self.ctrl.moveL(target, speed, self.cfg.acceleration, True):  # asynchronous: watched below
            raise IgaError(f"ur5 {self.host}: guarded moveL to {target} was rejected", exit_code=15)
        # Twice the travel time, plus a second for acceleration: a descent still going then is stopped.
        cycles = math.ceil((2.0 * math.dist(start[:3], target[:3]) / speed + 1.0) * CONTROL_HZ)
        touched = False
        for _ in range(cycles):
            t = self.ctrl.initPeriod()
            f = self.recv.getActualTCPForce()
            if self.ctrl.toolContact(DOWN) > 0 or math.dist(f[:3], f0[:3]) >= force:
                self.ctrl.stopL(STOP_DECEL)
                touched = True
                break
            if self.ctrl.getAsyncOperationProgress() < 0:  # the moveL ended: until_z reached without contact
                break
            self.ctrl.waitPeriod(t)
        else:
            self.ctrl.stopL(STOP_DECEL)
            raise IgaError(f"ur5 {self.host}: the guarded descent to z = {target[2]:.4f} m did not end in {cycles} control cycles; stopped",
                           exit_code=15)
        return float(self.recv.getActualTCPPose()[2]), touched
