"""Eye-to-hand calibration on synthetic poses: exact math, then rendered ChArUco images through the CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from iga_jax.deploy import calibrate
from tests.conftest import iga

K = np.array([[800.0, 0, 320.0], [0, 800.0, 240.0], [0, 0, 1]])
BOARD = calibrate.Board(5, 4, 0.04, 0.03, "DICT_5X5_100")


def _T(rvec, t):
    T = np.eye(4)
    T[:3, :3], _ = cv2.Rodrigues(np.asarray(rvec, float))
    T[:3, 3] = t
    return T


def _look(forward, pos):
    """Camera pose in the base frame: optical axis along `forward`, image y down (base z up)."""
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = pos
    return T


# Ground truth: a camera 0.6 m in front of the robot looking back at it and slightly down; the
# board is 10 cm in front of the flange, facing the camera.
T_BASE_CAM = _look([-1.0, 0.1, -0.3], [1.0, 0.05, 0.55])
T_GRIP_BOARD = _T([0.0, 0.0, 0.0], [-0.1, -0.08, 0.10])


def _poses(n, seed=0, amp=0.5):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        # The board faces the camera, tilted up to ~30 deg about each axis, moved within +-6 cm:
        # varied rotations are what make hand-eye calibration well conditioned.
        T = T_BASE_CAM @ _T(rng.uniform(-amp, amp, 3), [0, 0, 0])
        T[:3, 3] = [0.45 + rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), 0.40 + rng.uniform(-0.06, 0.06)]
        out.append(T)
    return out


def test_solve_recovers_extrinsics_from_exact_poses():
    grip = _poses(10)
    cam = [calibrate.invert(T_BASE_CAM) @ Tg @ T_GRIP_BOARD for Tg in grip]
    T = calibrate.solve_eye_to_hand(grip, cam, "tsai")
    assert np.abs(T[:3, 3] - T_BASE_CAM[:3, 3]).max() < 1e-6
    assert np.abs(T[:3, :3] - T_BASE_CAM[:3, :3]).max() < 1e-6
    res = calibrate.residual(T, grip, cam)
    assert res["translation_mm_rms"] < 1e-3 and res["rotation_deg_rms"] < 1e-3
    # A wrong answer shows up in the residual.
    bad = T.copy()
    bad[0, 3] += 0.01
    assert calibrate.residual(bad, grip, cam)["translation_mm_rms"] > 1.0


def _render(T_cam_board, size=(640, 480), ppm=4000):
    """Image of the board at pose T_cam_board, by warping the flat board image through K [r1 r2 t]."""
    cv_board = BOARD.cv()
    w_m, h_m = BOARD.squares_x * BOARD.square_m, BOARD.squares_y * BOARD.square_m
    flat = cv_board.generateImage((int(w_m * ppm), int(h_m * ppm)), marginSize=0, borderBits=1)
    H = K @ np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]]) @ np.diag([1 / ppm, 1 / ppm, 1])
    img = cv2.warpPerspective(flat, H, size, flags=cv2.INTER_AREA, borderValue=200)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def test_board_pose_from_a_rendered_image():
    T_cb = calibrate.invert(T_BASE_CAM) @ _poses(1)[0] @ T_GRIP_BOARD
    T = calibrate.board_pose(_render(T_cb), BOARD, K)
    assert T is not None
    assert np.abs(T[:3, 3] - T_cb[:3, 3]).max() < 5e-3  # depth is the weak axis: 5 mm at 0.7 m


@pytest.mark.slow
def test_cli_handeye_on_rendered_views(tmp_path):
    grip = _poses(12, seed=1)
    frames = []
    for i, Tg in enumerate(grip):
        img = _render(calibrate.invert(T_BASE_CAM) @ Tg @ T_GRIP_BOARD)
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), img)
        rvec, _ = cv2.Rodrigues(Tg[:3, :3])
        frames.append({"image": f"{i:03d}.png", "pose": [*Tg[:3, 3], *rvec.ravel()]})
    frames.append({"image": "blank.png", "pose": [0.5, 0, 0.4, 0, 0, 0]})
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640, 3), 128, np.uint8))
    (tmp_path / "poses.json").write_text(json.dumps({"frames": frames}))
    (tmp_path / "cam.json").write_text(json.dumps({"width": 640, "height": 480, "fx": 800.0, "fy": 800.0, "cx": 320.0, "cy": 240.0}))
    r = iga("calibrate", "handeye", "--images", str(tmp_path), "--poses", str(tmp_path / "poses.json"),
            "--camera", str(tmp_path / "cam.json"), "--board", "5x4", "--square", "0.04", "--marker", "0.03",
            "--out", str(tmp_path / "handeye.json"))
    assert r.returncode == 0, r.stderr
    out = json.loads((tmp_path / "handeye.json").read_text())
    T = np.asarray(out["T_base_camera"])
    assert np.abs(T[:3, 3] - T_BASE_CAM[:3, 3]).max() < 2e-3  # 2 mm from rendered, detected corners
    assert out["frames_skipped"] == ["blank.png"]
    assert 0 < out["residual"]["translation_mm_rms"] < 2.0
    # The file plugs into a camera file as "extrinsics".
    from iga_jax.deploy.inputs import load_camera

    (tmp_path / "cam2.json").write_text(json.dumps({"width": 640, "height": 480, "fx": 800.0, "fy": 800.0, "cx": 320.0, "cy": 240.0, "extrinsics": "handeye.json"}))
    assert np.allclose(load_camera(tmp_path / "cam2.json").T_base_camera, T)


def test_cli_handeye_bad_poses_file_is_one_line(tmp_path):
    (tmp_path / "cam.json").write_text(json.dumps({"fx": 1, "fy": 1, "cx": 1, "cy": 1}))
    r = iga("calibrate", "handeye", "--images", str(tmp_path), "--poses", str(tmp_path / "missing.json"),
            "--camera", str(tmp_path / "cam.json"), "--out", str(tmp_path / "h.json"))
    assert r.returncode == 13 and len(r.stderr.strip().splitlines()) == 1 and "no such file" in r.stderr
