"""The guarded approach, the same in the simulator and on the arm: the simulated gripper stops on
contact, a command below the table is a protective stop, and the UR5 adapter sends ur-rtde the
guarded move, the gripper width and the lift, checked call by call against a double that has
ur-rtde's method names and signatures."""

from __future__ import annotations

import inspect
import json
import math
import sys
import types

import numpy as np
import pytest

from iga_jax.deploy.guarded import Descent, guarded_descent
from iga_jax.deploy.robots.base import tool_rotvec, waypoints
from iga_jax.deploy.robots.drivers import RobotConfig
from iga_jax.deploy.robots.ur5 import UR5
from iga_jax.errors import ConfigError

DOWN = [*tool_rotvec(90.0)]


def _grasp(z, ground=0.0, opening=0.032):
    a = {"primitive": "grasp", "frame": "base", "units": "m", "position": [0.4, -0.1, z], "angle_deg": 90.0, "opening_m": opening,
         "width_m": 0.02, "ground_height_m": ground}
    return {**a, "guarded": guarded_descent(a, Descent())}


def test_guarded_record_descends_to_the_plan_or_touches_down():
    high = _grasp(0.03)["guarded"]  # fingertips 3 cm above the table: stop at the plan (or on contact before it)
    assert high["until_z"] == pytest.approx(0.03) and not high["touch"] and high["from_z"] == pytest.approx(0.05)
    flat = _grasp(0.0005)["guarded"]  # a flat part: fingertips onto the table, at most 1 cm below where it was seen
    assert flat["touch"] and flat["until_z"] == pytest.approx(-0.01) and flat["back_off_m"] == pytest.approx(0.0005)
    assert high["back_off_m"] == 0.0
    push = {"primitive": "push", "frame": "base", "start": [0.3, 0.0, 0.005], "end": [0.3, 0.13, 0.005], "direction": [0, 1, 0], "ground_height_m": 0.0}
    g = guarded_descent(push, Descent())
    assert g["touch"] and g["back_off_m"] == pytest.approx(0.005) and g["until_z"] == pytest.approx(-0.01)
    names = [w.name for w in waypoints({**push, "guarded": g})]
    assert names == ["close", "pre_push", "guard_start", "push_start", "push_end", "retreat"]


def test_descent_and_robot_config_errors_are_one_line(tmp_path):
    from iga_jax.deploy.safety import load_safety

    for raw, needle in [({"descent": {"force_n": -1}}, "descent.force_n: expected a positive number, found -1"),
                        ({"robot": {"gripper_driver": {"type": "robotiq", "port": "x"}}}, "robot.gripper_driver.port: expected an integer, found 'x'"),
                        ({"robot": {"gripper_driver": {"type": "suction"}}}, "robot.gripper_driver.type: expected one of digital_output, robotiq, callback"),
                        ({"robot": {"gripper_driver": {"type": "callback"}}}, "robot.gripper_driver.function: required for type callback")]:
        p = tmp_path / "s.json"
        p.write_text(json.dumps(raw))
        with pytest.raises(ConfigError, match=needle.replace("(", r"\(")) as e:
            load_safety(p)
        assert "\n" not in str(e.value) and str(p) in str(e.value)
    p.write_text(json.dumps({"robot": {"speed_mps": 0.2, "gripper_driver": {"type": "robotiq", "force": 50}}, "descent": {"speed_mps": 0.02}}))
    cfg = load_safety(p)
    assert cfg.robot.gripper_driver == {"type": "robotiq", "port": 63352, "closed_position": 230, "speed": 255, "force": 50, "wait_s": 0.8}
    assert cfg.descent.speed_mps == 0.02 and cfg.to_dict()["robot"]["speed_mps"] == 0.2


# ---------------------------------------------------------------- the simulated executor

pybullet = pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def spec1():
    from iga_jax.data.sim import eval_scene

    return eval_scene(1, tasks=20, width=320, height=240)[2]


def _table_and_block(spec, top=0.03):
    """Scene 1's table alone, and a fixed 6 x 6 cm block rising `top` above it at (0.5, 0)."""
    from iga_jax.data.sim import reload_scene

    live = reload_scene(spec)
    p = live.p
    for inst, uid in list(live.bodies.items()):
        if inst != 0:
            p.removeBody(uid)
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, top / 2])
    p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape, basePosition=[0.5, 0.0, top / 2])
    return live


def test_sim_guarded_descent_stops_at_a_raised_block_not_at_the_commanded_depth(spec1):
    from iga_jax.closedloop import execute as ex

    live = _table_and_block(spec1, top=0.03)
    try:
        b = ex.GripperBackend(live)
        b.set_gripper(True)
        b.move_linear([0.5, 0.0, 0.1, *DOWN])
        g = {"until_z": 0.0, "speed_mps": 0.05, "force_n": 15.0, "target_z": 0.0, "back_off_m": 0.0}
        reached, touched = b.guarded_move([0.5, 0.0, 0.0, *DOWN], g)
        assert touched and reached == pytest.approx(0.03, abs=0.003)  # on the block's top, 3 cm above the commanded depth
        b.settle(0.5)
        assert b._tcp_actual()[2] == pytest.approx(reached, abs=0.002)  # it holds there, not pressing on toward z = 0
        # Beside the block nothing is in the way: the same move ends at its until_z, untouched.
        b.move_linear([0.6, 0.0, 0.1, *DOWN])
        reached, touched = b.guarded_move([0.6, 0.0, 0.0, *DOWN], {**g, "until_z": 0.02})
        assert not touched and reached == pytest.approx(0.02, abs=0.002)
    finally:
        live.close()


def test_sim_push_touches_down_and_runs_its_line_above_the_touch(spec1):
    """A push planned 5 mm above a table seen 2 cm too low: the guarded approach finds the surface it
    lands on (the block), backs off 5 mm and runs the line there, where a plain move would have
    been commanded into the block."""
    from iga_jax.closedloop import execute as ex
    from iga_jax.deploy.robots.base import run_path

    live = _table_and_block(spec1, top=0.02)
    try:
        b = ex.GripperBackend(live)
        push = {"primitive": "push", "frame": "base", "start": [0.49, -0.02, 0.005], "end": [0.49, 0.02, 0.005], "direction": [0, 1, 0], "ground_height_m": 0.0}
        path = waypoints({**push, "guarded": guarded_descent(push, Descent())})
        done = run_path(path, b)
        assert done[0]["touched"] and done[0]["reached_z"] == pytest.approx(0.02, abs=0.003)
        assert done[0]["shift_m"] == pytest.approx(0.02, abs=0.003)
        assert b.target[0][2] == pytest.approx(0.02 + 0.005 + 0.1, abs=0.004)  # the retreat, shifted with the line
    finally:
        live.close()


def test_a_command_below_the_table_is_a_protective_stop_and_a_failed_task(spec1):
    from iga_jax.closedloop import execute as ex
    from iga_jax.data.sim import eval_scene, reload_scene

    sc = eval_scene(1, tasks=20, width=320, height=240)[0]
    task = next(t for t in sc["tasks"] if t["action"] == "grasp")
    live = reload_scene(spec1)
    try:
        plain = {"primitive": "grasp", "frame": "base", "position": [0.5, 0.1, -0.003], "angle_deg": 0.0}  # no guard: a plain moveL
        out, backend = ex.execute(live, waypoints(plain), task, ex.Criteria())
        assert not out.success and out.reason.startswith("protective stop: descend commanded the fingertips to z = -3.0 mm, below the table")
        assert out.metrics["protective_stop"] == "descend"
        assert backend._tcp_actual()[2] > 0.05  # it never went down: the arm stopped at the command, nothing was clamped
    finally:
        live.close()


# ---------------------------------------------------------------- the UR5 adapter against an ur-rtde double


class _World:
    """The double's arm: a TCP that moves at the commanded speed each control cycle (500 Hz) and
    stops on a surface at `surface_z` under it, where the force sensor then reads 30 N."""

    def __init__(self, surface_z):
        self.surface_z = surface_z
        self.tcp = [0.4, -0.1, 0.3, *DOWN]
        self.calls: list[tuple] = []
        self.motion = None  # (target, speed) of an asynchronous moveL

    def log(self, name, fn, *args, **kw):
        bound = inspect.signature(fn).bind(None, *args, **kw)  # ur-rtde's own signature: a wrong argument raises here
        bound.apply_defaults()
        self.calls.append((name, {k: v for k, v in bound.arguments.items() if k != "self"}))

    def contact(self):
        return self.tcp[2] <= self.surface_z + 1e-9

    def cycle(self):
        if self.motion is None:
            return
        target, speed = self.motion
        dz = target[2] - self.tcp[2]
        step = math.copysign(min(abs(dz), speed / 500.0), dz)
        nz = self.tcp[2] + step
        if step < 0 and nz <= self.surface_z:
            nz = self.surface_z
        self.tcp = [target[0], target[1], nz, *target[3:]]
        if abs(target[2] - nz) < 1e-12:
            self.motion = None


def _rtde_modules(world):
    W = world

    class RTDEControlInterface:
        def __init__(self, hostname, frequency=-1.0, flags=0xFF, ur_cap_port=50002, rt_priority=0):
            W.log("RTDEControlInterface", RTDEControlInterface.__init__, hostname, frequency, flags, ur_cap_port, rt_priority)

        def moveL(self, pose, speed=0.25, acceleration=1.2, asynchronous=False):
            W.log("moveL", RTDEControlInterface.moveL, pose, speed, acceleration, asynchronous)
            if asynchronous:
                W.motion = (list(pose), speed)
            else:
                W.tcp = list(pose)
            return True

        def stopL(self, a=10.0, asynchronous=False):
            W.log("stopL", RTDEControlInterface.stopL, a, asynchronous)
            W.motion = None

        def zeroFtSensor(self):
            W.log("zeroFtSensor", RTDEControlInterface.zeroFtSensor)
            return True

        def toolContact(self, direction):
            return 1 if W.contact() and direction[2] < 0 else 0

        def getAsyncOperationProgress(self):
            return 0 if W.motion is not None else -1

        def initPeriod(self):
            W.cycle()
            return 0

        def waitPeriod(self, t_cycle_start):
            pass

        def stopScript(self):
            W.log("stopScript", RTDEControlInterface.stopScript)

        def disconnect(self):
            W.log("disconnect control", RTDEControlInterface.disconnect)

    class RTDEReceiveInterface:
        def __init__(self, hostname, frequency=-1.0, variables=(), verbose=False, use_upper_range_registers=False, rt_priority=0):
            W.log("RTDEReceiveInterface", RTDEReceiveInterface.__init__, hostname, frequency, variables, verbose, use_upper_range_registers, rt_priority)

        def getActualTCPPose(self):
            return list(W.tcp)

        def getActualTCPForce(self):
            return [0.0, 0.0, 30.0 if W.contact() else 0.0, 0.0, 0.0, 0.0]

        def disconnect(self):
            W.log("disconnect receive", RTDEReceiveInterface.disconnect)

    class RTDEIOInterface:
        def __init__(self, hostname, verbose=False, use_upper_range_registers=False):
            W.log("RTDEIOInterface", RTDEIOInterface.__init__, hostname, verbose, use_upper_range_registers)

        def setStandardDigitalOut(self, output_id, signal_level):
            W.log("setStandardDigitalOut", RTDEIOInterface.setStandardDigitalOut, output_id, signal_level)
            return True

        def disconnect(self):
            W.log("disconnect io", RTDEIOInterface.disconnect)

    mods = {}
    for name, cls in (("rtde_control", RTDEControlInterface), ("rtde_receive", RTDEReceiveInterface), ("rtde_io", RTDEIOInterface)):
        m = types.ModuleType(name)
        setattr(m, cls.__name__, cls)
        mods[name] = m
    return mods


class _Socket:
    def __init__(self, world, addr):
        self.world = world
        world.calls.append(("connect", {"address": addr}))

    def sendall(self, data):
        self.world.calls.append(("robotiq", {"command": data.decode().strip()}))

    def recv(self, n):
        return b"ack"

    def close(self):
        self.world.calls.append(("close socket", {}))


def _run_ur5(monkeypatch, action, driver, surface_z):
    import socket

    world = _World(surface_z)
    for name, m in _rtde_modules(world).items():
        monkeypatch.setitem(sys.modules, name, m)
    monkeypatch.setattr(socket, "create_connection", lambda addr, timeout=None: _Socket(world, addr))
    monkeypatch.setattr("time.sleep", lambda s: None)
    robot = UR5("10.0.0.2", config=RobotConfig.from_dict({"gripper_driver": driver}), stroke_m=0.085)
    robot.execute(waypoints(action))
    return world, robot


def _motion(world):
    """The calls that command something, poses rounded to a micrometre (float sums differ in the last bits)."""
    def r(v):
        return [round(x, 6) for x in v] if isinstance(v, list) else v

    return [(n, {k: r(v) for k, v in a.items()}) for n, a in world.calls if n not in ("RTDEControlInterface", "RTDEReceiveInterface")]


def test_ur5_grasp_is_a_guarded_move_then_the_width_then_the_lift(monkeypatch):
    """A flat part's grasp (fingertips planned 0.5 mm above a table seen at z = 0) on a table that is
    really 2 mm higher: the guarded moveL toward 1 cm below the table is stopped on contact at 2 mm;
    the Robotiq opens to the planned 32 mm before and closes after; then the lift."""
    action = _grasp(0.0005)
    world, robot = _run_ur5(monkeypatch, action, {"type": "robotiq"}, surface_z=0.002)
    r = [round(v, 6) for v in DOWN]
    x, y = 0.4, -0.1
    open_pos = round(230 * (1 - 0.032 / 0.085))
    assert _motion(world) == [
        ("connect", {"address": ("10.0.0.2", 63352)}),
        ("robotiq", {"command": "SET ACT 1"}),
        ("robotiq", {"command": f"SET POS {open_pos} SPE 255 FOR 100 GTO 1"}),
        ("moveL", {"pose": [x, y, 0.1005, *r], "speed": 0.1, "acceleration": 0.3, "asynchronous": False}),  # pre-grasp
        ("moveL", {"pose": [x, y, 0.0205, *r], "speed": 0.1, "acceleration": 0.3, "asynchronous": False}),  # where the guard starts
        ("zeroFtSensor", {}),
        ("moveL", {"pose": [x, y, -0.01, *r], "speed": 0.05, "acceleration": 0.3, "asynchronous": True}),  # guarded, watched
        ("stopL", {"a": 3.0, "asynchronous": False}),  # stopped by the contact
        ("moveL", {"pose": [x, y, 0.0025, *r], "speed": 0.1, "acceleration": 0.3, "asynchronous": False}),  # back off the planned 0.5 mm
        ("robotiq", {"command": "SET POS 230 SPE 255 FOR 100 GTO 1"}),  # close
        ("moveL", {"pose": [x, y, 0.1525, *r], "speed": 0.1, "acceleration": 0.3, "asynchronous": False}),  # lift, shifted with the touch
        ("stopScript", {}), ("disconnect control", {}), ("disconnect receive", {}), ("close socket", {}),
    ]
    assert robot.guarded == [{"name": "descend", "reached_z": 0.002, "touched": True, "shift_m": 0.002}]


def test_ur5_digital_output_gripper_and_a_descent_that_reaches_its_depth(monkeypatch):
    """A grasp 3 cm above the table, nothing under the fingertips: the guarded move runs to the planned
    height (the async moveL finishes, no stopL); the digital output opens (low) and closes (high)."""
    world, robot = _run_ur5(monkeypatch, _grasp(0.03), {"type": "digital_output", "output": 3}, surface_z=0.0)
    names = [(n, a.get("output_id"), a.get("signal_level")) for n, a in _motion(world)]
    assert names == [("RTDEIOInterface", None, None), ("setStandardDigitalOut", 3, False), ("moveL", None, None), ("moveL", None, None),
                     ("zeroFtSensor", None, None), ("moveL", None, None), ("setStandardDigitalOut", 3, True), ("moveL", None, None),
                     ("stopScript", None, None), ("disconnect control", None, None), ("disconnect receive", None, None), ("disconnect io", None, None)]
    assert robot.guarded == [{"name": "descend", "reached_z": 0.03, "touched": False, "shift_m": 0.0}]


def test_ur5_push_backs_off_above_the_touch_and_runs_its_line_there(monkeypatch):
    push = {"primitive": "push", "frame": "base", "start": [0.3, 0.0, 0.005], "end": [0.3, 0.13, 0.005], "direction": [0.0, 1.0, 0.0], "ground_height_m": 0.0}
    world, robot = _run_ur5(monkeypatch, {**push, "guarded": guarded_descent(push, Descent())}, {"type": "digital_output"}, surface_z=0.003)
    moves = [a["pose"][2] for n, a in world.calls if n == "moveL"]
    # pre-push, guard start, guarded (to 1 cm below the seen table), back off to 5 mm above the touch, the line, the retreat
    assert moves == pytest.approx([0.105, 0.025, -0.01, 0.008, 0.008, 0.108])
    assert np.isclose(robot.guarded[0]["shift_m"], 0.003)
