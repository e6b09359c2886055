"""Eye-to-hand calibration: a fixed camera, a ChArUco board held by the gripper -> T_base_camera.

For each robot pose i we know T_base_gripper_i (the robot's TCP pose) and measure the board in
the camera, T_cam_board_i. The board is rigid in the gripper, so
    T_gripper_board = inv(T_base_gripper_i) @ T_base_cam @ T_cam_board_i   for every i.
cv2.calibrateHandEye solves the eye-in-hand problem AX = XB; passing the *inverted* robot poses
(base-to-gripper instead of gripper-to-base) turns its "camera-to-gripper" output into
camera-to-base, the eye-to-hand solution. The residual is how much T_gripper_board, which should
be constant, varies over the poses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from iga_jax.errors import CameraError

METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


def pose_to_matrix(pose: Sequence[float]) -> np.ndarray:
    """[x, y, z, rx, ry, rz] (metres, axis-angle: the UR TCP pose) -> 4x4."""
    p = np.asarray(pose, np.float64)
    if p.shape != (6,) or not np.isfinite(p).all():
        raise CameraError(f"robot pose: expected [x, y, z, rx, ry, rz], found {list(np.ravel(p))}")
    T = np.eye(4)
    T[:3, :3], _ = cv2.Rodrigues(p[3:])
    T[:3, 3] = p[:3]
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


@dataclasses.dataclass(frozen=True)
class Board:
    squares_x: int
    squares_y: int
    square_m: float
    marker_m: float
    dictionary: str = "DICT_5X5_100"

    def cv(self):
        d = getattr(cv2.aruco, self.dictionary, None)
        if d is None:
            raise CameraError(f"--dict: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100, DICT_4X4_50)")
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, cv2.aruco.getPredefinedDictionary(d))


def board_pose(image: np.ndarray, board: Board, K: np.ndarray, dist: np.ndarray | None = None, min_corners: int = 6) -> np.ndarray | None:
    """T_cam_board (4x4) of a ChArUco board in a grey or BGR image, or None if too few corners are seen."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    cv_board = board.cv()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(cv_board).detectBoard(gray)
    if ids is None or len(ids) < min_corners:
        return None
    obj, img = cv_board.matchImagePoints(corners, ids)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, np.zeros(5) if dist is None else dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    T = np.eye(4)
    T[:3, :3], _ = cv2.Rodrigues(rvec)
    T[:3, 3] = tvec.ravel()
    return T


def solve_eye_to_hand(T_base_gripper: Sequence[np.ndarray], T_cam_board: Sequence[np.ndarray], method: str = "tsai") -> np.ndarray:
    """T_base_camera from paired robot poses and board poses (at least 3, with varied rotations)."""
    if len(T_base_gripper) != len(T_cam_board) or len(T_base_gripper) < 3:
        raise CameraError(f"hand-eye calibration needs at least 3 usable poses, found {min(len(T_base_gripper), len(T_cam_board))}")
    if method not in METHODS:
        raise CameraError(f"--method: expected one of {', '.join(METHODS)}, found {method!r}")
    inv = [invert(T) for T in T_base_gripper]  # base->gripper: the eye-to-hand trick
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in inv], [T[:3, 3] for T in inv],
        [T[:3, :3] for T in T_cam_board], [T[:3, 3] for T in T_cam_board],
        method=METHODS[method],
    )
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t.ravel()
    if not np.isfinite(out).all():
        raise CameraError("hand-eye calibration failed (degenerate poses: rotate the gripper about at least two axes)")
    return out


def residual(T_base_camera: np.ndarray, T_base_gripper: Sequence[np.ndarray], T_cam_board: Sequence[np.ndarray]) -> dict[str, float]:
    """Spread of the implied board-in-gripper pose: translation (mm) and rotation (deg) about its mean."""
    Ts = [invert(Tg) @ T_base_camera @ Tc for Tg, Tc in zip(T_base_gripper, T_cam_board, strict=True)]
    t = np.stack([T[:3, 3] for T in Ts])
    dt = np.linalg.norm(t - t.mean(0), axis=1) * 1e3
    # Chordal mean rotation: project the mean matrix back onto SO(3).
    U, _, Vt = np.linalg.svd(np.mean([T[:3, :3] for T in Ts], axis=0))
    R_mean = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    ang = [np.degrees(np.linalg.norm(cv2.Rodrigues(R_mean.T @ T[:3, :3])[0])) for T in Ts]
    return {
        "translation_mm_rms": float(np.sqrt(np.mean(dt**2))),
        "translation_mm_max": float(dt.max()),
        "rotation_deg_rms": float(np.sqrt(np.mean(np.square(ang)))),
        "rotation_deg_max": float(np.max(ang)),
        "poses": len(Ts),
    }
