"""Robot and camera adapters: waypoints, the UR5 dry run, the sim interface, file replay."""

from __future__ import annotations

import io
import json
import math
import sys

import cv2
import numpy as np
import pytest

from iga_jax.deploy.cameras.files import FilesCamera
from iga_jax.deploy.robots import make_robot, tool_rotvec, waypoints
from iga_jax.deploy.robots.sim import SimRobot
from iga_jax.errors import ConfigError, ImageError

GRASP = {"primitive": "grasp", "frame": "base", "units": "m", "position": [0.4, -0.1, 0.03], "angle_deg": 30.0}
PUSH = {"primitive": "push", "frame": "base", "units": "m", "start": [0.3, 0.0, 0.02], "end": [0.3, 0.13, 0.02],
        "direction": [0.0, 1.0, 0.0], "length": 0.13}


def test_tool_rotvec_points_down_and_turns_the_jaw_axis():
    R, _ = cv2.Rodrigues(np.asarray(tool_rotvec(30.0)))
    assert R[:, 2] == pytest.approx([0, 0, -1], abs=1e-9)  # tool z down
    assert R[:, 0] == pytest.approx([math.cos(math.radians(30)), math.sin(math.radians(30)), 0], abs=1e-9)  # jaw axis


def test_grasp_waypoints_pre_grasp_descend_close_lift():
    path = waypoints(GRASP, approach=0.1, lift=0.15)
    assert [w.name for w in path] == ["open", "pre_grasp", "descend", "close", "lift"]
    assert path[1].pose[:3] == pytest.approx((0.4, -0.1, 0.13))
    assert path[2].pose[:3] == pytest.approx((0.4, -0.1, 0.03))
    assert path[3].gripper == "close" and path[3].pose is None
    assert path[4].pose[2] == pytest.approx(0.18)


def test_push_waypoints_are_a_straight_line_at_one_height():
    path = waypoints(PUSH)
    names = [w.name for w in path]
    assert names == ["close", "pre_push", "push_start", "push_end", "retreat"]
    s, e = np.array(path[2].pose[:3]), np.array(path[3].pose[:3])
    assert np.linalg.norm(e - s) == pytest.approx(0.13) and s[2] == e[2]


def test_2d_actions_cannot_drive_a_robot():
    with pytest.raises(ConfigError, match="3-D action"):
        waypoints({"primitive": "grasp", "frame": "image", "position": [1, 2], "angle_deg": 0})


def test_ur5_dry_run_prints_waypoints_without_importing_rtde():
    out = io.StringIO()
    robot = make_robot("ur5", host=None, dry_run=True, stream=out)
    robot.execute(waypoints(GRASP))
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    assert [x["name"] for x in lines] == ["open", "pre_grasp", "descend", "close", "lift"]
    assert all(x["dry_run"] for x in lines)
    assert "rtde_control" not in sys.modules
    with pytest.raises(ConfigError, match="robot-host"):
        make_robot("ur5", host=None, dry_run=False)


def test_sim_robot_drives_its_backend_in_order():
    calls = []

    class Backend:
        def move_linear(self, pose):
            calls.append(("move", tuple(round(x, 6) for x in pose[:3])))

        def set_gripper(self, closed):
            calls.append(("grip", closed))

    robot = SimRobot(Backend())
    robot.execute(waypoints(PUSH, approach=0.1))
    assert calls == [("grip", True), ("move", (0.3, 0.0, 0.12)), ("move", (0.3, 0.0, 0.02)),
                     ("move", (0.3, 0.13, 0.02)), ("move", (0.3, 0.13, 0.12))]
    assert len(robot.log) == 5


def test_grasp_opening_reaches_the_backend():
    calls = []

    class Backend:
        def move_linear(self, pose):
            calls.append("move")

        def set_gripper(self, closed, width=None):
            calls.append(("grip", closed, width))

    path = waypoints({**GRASP, "opening_m": 0.032})
    assert path[0].name == "open" and path[0].width == 0.032 and path[0].to_dict()["width"] == 0.032
    SimRobot(Backend()).execute(path)
    assert calls[0] == ("grip", False, 0.032) and ("grip", True, None) in calls


def test_files_camera_replays_frames_in_order(tmp_path):
    cam = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0, "depth_scale": 0.001,
           "T_base_camera": np.eye(4).tolist()}
    (tmp_path / "camera.json").write_text(json.dumps(cam))
    for i, colour in enumerate(((255, 0, 0), (0, 255, 0))):
        rgb = np.zeros((48, 64, 3), np.uint8)
        rgb[:] = colour
        cv2.imwrite(str(tmp_path / f"f{i}_rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp_path / f"f{i}_depth.png"), np.full((48, 64), 500 + i * 100, np.uint16))
    frames = list(FilesCamera(tmp_path))
    assert [f.name for f in frames] == ["f0", "f1"]
    assert tuple(frames[0].rgb[0, 0]) == (255, 0, 0)  # RGB order, not OpenCV's BGR
    assert frames[1].depth_m[0, 0] == pytest.approx(0.6)
    assert frames[0].camera.intrinsics.fx == 50.0
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImageError, match="no \\*_rgb.png"):
        FilesCamera(tmp_path / "empty")


def test_realsense_without_the_sdk_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails as if not installed
    from iga_jax.deploy.cameras.realsense import RealSenseCamera

    with pytest.raises(ConfigError, match=r"iga-jax\[camera\]"):
        RealSenseCamera(np.eye(4))
