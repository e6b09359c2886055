"""The arm adapter's settings and the gripper drivers: the safety file's `robot` section.

    "robot": {
      "speed_mps": 0.1, "acceleration": 0.3,          moveL speed (m/s) and acceleration (m/s^2)
      "gripper_driver": {"type": "digital_output", "output": 0, "close_level": true, "wait_s": 0.6}
                     or {"type": "robotiq", "port": 63352, "closed_position": 230, "speed": 255, "force": 100, "wait_s": 0.8}
                     or {"type": "callback", "function": "my_pkg.gripper:set_width", "wait_s": 0.0}
    }

digital_output  one standard digital output switches the gripper (pneumatic and simple electric
                grippers): it only opens fully, so the planned opening is not kept (a neighbour the
                planner avoided may be hit; prefer a width-commanding driver).
robotiq         a Robotiq 2F gripper through its URCap's socket (port 63352, the URCap's SET/GET
                variables): opens to the planned width (position 0 = fully open at the stroke,
                `closed_position` = closed), closes with `speed` and `force` (0-255).
callback        `function(closed: bool, width_m: float | None)` imported from "module:attr": any
                adaptive gripper with a width command.

numpy-free; the drivers are built by the UR5 adapter (deploy/robots/ur5.py) at execution time.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import time
from typing import Any

from iga_jax.errors import ConfigError, IgaError

DRIVER_FIELDS: dict[str, dict[str, tuple[type, Any]]] = {
    # field: (type, default)
    "digital_output": {"output": (int, 0), "close_level": (bool, True), "wait_s": (float, 0.6)},
    "robotiq": {"port": (int, 63352), "closed_position": (int, 230), "speed": (int, 255), "force": (int, 100), "wait_s": (float, 0.8)},
    "callback": {"function": (str, None), "wait_s": (float, 0.0)},
}
RANGES = {"output": (0, 7), "port": (1, 65535), "closed_position": (1, 255), "speed": (0, 255), "force": (0, 255)}


def _check_driver(raw: Any, where: str) -> dict[str, Any]:
    if not isinstance(raw, dict) or raw.get("type") not in DRIVER_FIELDS:
        found = raw.get("type") if isinstance(raw, dict) else raw
        raise ConfigError(f"{where}.type: expected one of {', '.join(DRIVER_FIELDS)}, found {found!r}")
    kind = raw["type"]
    spec = DRIVER_FIELDS[kind]
    unknown = set(raw) - set(spec) - {"type"}
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)} for type {kind} (known: {sorted(spec)})")
    out: dict[str, Any] = {"type": kind}
    for name, (typ, default) in spec.items():
        v = raw.get(name, default)
        if v is None:
            raise ConfigError(f"{where}.{name}: required for type {kind}")
        if typ is bool:
            ok = isinstance(v, bool)
        elif typ is int:
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif typ is float:
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
        else:
            ok = isinstance(v, str) and ":" in v
        if not ok:
            want = {bool: "true or false", int: "an integer", float: "a non-negative number", str: "'module:function'"}[typ]
            raise ConfigError(f"{where}.{name}: expected {want}, found {v!r}")
        if name in RANGES and not RANGES[name][0] <= v <= RANGES[name][1]:
            raise ConfigError(f"{where}.{name}: expected {RANGES[name][0]}..{RANGES[name][1]}, found {v!r}")
        out[name] = float(v) if typ is float else v
    return out


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    speed_mps: float = 0.1  # moveL speed
    acceleration: float = 0.3  # moveL acceleration, m/s^2
    gripper_driver: dict[str, Any] = dataclasses.field(default_factory=lambda: _check_driver({"type": "digital_output"}, "gripper_driver"))

    def to_dict(self) -> dict[str, Any]:
        return {"speed_mps": self.speed_mps, "acceleration": self.acceleration, "gripper_driver": dict(self.gripper_driver)}

    @classmethod
    def from_dict(cls, raw: Any, where: str = "robot") -> RobotConfig:
        known = ("speed_mps", "acceleration", "gripper_driver")
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: expected a JSON object with some of {list(known)}, found {raw!r}")
        unknown = set(raw) - set(known)
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)} (known: {list(known)})")
        kw: dict[str, Any] = {}
        for name in ("speed_mps", "acceleration"):
            if name in raw:
                v = raw[name]
                if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                    raise ConfigError(f"{where}.{name}: expected a positive number, found {v!r}")
                kw[name] = float(v)
        if "gripper_driver" in raw:
            kw["gripper_driver"] = _check_driver(raw["gripper_driver"], f"{where}.gripper_driver")
        return cls(**kw)


class DigitalOutputGripper:
    """Open/close on one standard digital output of the controller (rtde_io.RTDEIOInterface)."""

    opens_to_width = False

    def __init__(self, io, output: int = 0, close_level: bool = True, wait_s: float = 0.6, sleep=time.sleep):
        self.io, self.output, self.close_level, self.wait_s, self.sleep = io, output, close_level, wait_s, sleep

    def set(self, closed: bool, width: float | None = None) -> None:
        self.io.setStandardDigitalOut(self.output, self.close_level if closed else not self.close_level)
        self.sleep(self.wait_s)


class RobotiqGripper:
    """A Robotiq 2F gripper through the URCap's socket: `SET POS p SPE s FOR f GTO 1`, answered `ack`."""

    opens_to_width = True

    def __init__(self, conn, stroke_m: float, closed_position: int = 230, speed: int = 255, force: int = 100, wait_s: float = 0.8,
                 sleep=time.sleep):
        self.conn, self.stroke, self.closed = conn, stroke_m, closed_position
        self.speed, self.force, self.wait_s, self.sleep = speed, force, wait_s, sleep
        self._send("SET ACT 1")

    def position(self, closed: bool, width: float | None) -> int:
        """0 = open at the full stroke, `closed_position` = closed; linear in the opening between."""
        if closed:
            return self.closed
        w = self.stroke if width is None else min(max(width, 0.0), self.stroke)
        return round(self.closed * (1.0 - w / self.stroke))

    def _send(self, cmd: str) -> None:
        self.conn.sendall((cmd + "\n").encode("ascii"))
        reply = self.conn.recv(1024)
        if reply.strip() != b"ack":
            raise IgaError(f"robotiq gripper: {cmd!r} was answered {reply!r}, not 'ack'", exit_code=15)

    def set(self, closed: bool, width: float | None = None) -> None:
        self._send(f"SET POS {self.position(closed, width)} SPE {self.speed} FOR {self.force} GTO 1")
        self.sleep(self.wait_s)


class CallbackGripper:
    """`function(closed, width_m)` from the user's own module: any gripper with a width command."""

    opens_to_width = True

    def __init__(self, function: str, wait_s: float = 0.0, sleep=time.sleep):
        mod, _, attr = function.partition(":")
        try:
            self.fn = getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError) as e:
            raise ConfigError(f"robot.gripper_driver.function: cannot import {function!r} ({e})") from None
        self.wait_s, self.sleep = wait_s, sleep

    def set(self, closed: bool, width: float | None = None) -> None:
        self.fn(closed, None if closed else width)
        self.sleep(self.wait_s)


def make_gripper_driver(cfg: dict[str, Any], *, host: str | None, stroke_m: float, io_factory, socket_factory, sleep=time.sleep):
    """The configured driver. `io_factory(host)` gives an RTDEIOInterface, `socket_factory((host, port))` a connected socket."""
    kind = cfg["type"]
    if kind == "digital_output":
        return DigitalOutputGripper(io_factory(host), cfg["output"], cfg["close_level"], cfg["wait_s"], sleep=sleep)
    if kind == "robotiq":
        return RobotiqGripper(socket_factory((host, cfg["port"])), stroke_m, cfg["closed_position"], cfg["speed"], cfg["force"], cfg["wait_s"], sleep=sleep)
    return CallbackGripper(cfg["function"], cfg["wait_s"], sleep=sleep)
