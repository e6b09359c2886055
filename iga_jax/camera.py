"""The pinhole camera model, once, for the scene generator, the dataset records and the controller (numpy only).

Conventions (docs/ARCHITECTURE.md):
- Camera frame: x right, y down, z forward along the optical axis (OpenCV / RealSense); pixel
  centres at integers (iga_jax/geometry.py).
- `T_base_camera` (4x4, a dataset's `cam_to_base`) maps camera-frame points to the robot base frame.
- A simulator's OpenGL camera (x right, y up, looking down -z) becomes this model through `from_opengl`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# OpenGL camera axes -> OpenCV camera axes (y and z flipped).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @classmethod
    def from_json(cls, d: dict) -> Intrinsics:
        """From the keys a scene.json camera and a CAM.json share (width, height, fx, fy, cx, cy)."""
        return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]))

    def to_json(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy)}


def deproject(K: Intrinsics, u, v, z) -> np.ndarray:
    """Pixel (u, v) at depth z (metres along the optical axis) -> camera-frame point [3]; arrays of
    pixels give [3, *shape]."""
    x, y = (u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy
    return np.array(np.broadcast_arrays(x, y, z), np.float64)


def to_base(T_base_camera: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """Camera-frame point [3] (or points [3, N]) -> base frame."""
    p = np.asarray(p_cam, np.float64)
    t = T_base_camera[:3, 3] if p.ndim == 1 else T_base_camera[:3, 3:4]
    return np.asarray(T_base_camera[:3, :3] @ p + t, np.float64)


def to_camera(T_base_camera: np.ndarray, p_base) -> np.ndarray:
    """Base-frame point [3] -> camera frame (the inverse of to_base)."""
    R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
    return R.T @ (np.asarray(p_base, np.float64) - t)


def project(K: Intrinsics, T_base_camera: np.ndarray, p_base) -> np.ndarray:
    """Base-frame point [3] -> pixel (u, v) [2] (the inverse of deproject + to_base)."""
    pc = to_camera(T_base_camera, p_base)
    z = max(float(pc[2]), 1e-9)
    return np.array([K.fx * pc[0] / z + K.cx, K.fy * pc[1] / z + K.cy])


def image_to_base(depth_m: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray) -> np.ndarray:
    """Every pixel of a depth image [H, W] (metres) as a base-frame point: [3, H, W]."""
    z = np.asarray(depth_m, np.float64)
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return to_base(T_base_camera, deproject(K, u, v, z).reshape(3, -1)).reshape(3, h, w)


def from_opengl(view, proj, width: int, height: int, *, cx: float, cy: float) -> tuple[Intrinsics, np.ndarray]:
    """(Intrinsics, T_base_camera) of an OpenGL camera: `view` (world -> OpenGL camera) and `proj`
    (the perspective projection), each 16 floats column-major as pybullet gives them. The principal
    point is the renderer's to say (where it samples a pixel), so it is an argument."""
    P = np.reshape(proj, (4, 4)).T
    V = np.reshape(view, (4, 4)).T
    T = np.linalg.inv(GL_TO_CV @ V)
    return Intrinsics(int(width), int(height), float(P[0, 0] * width / 2), float(P[1, 1] * height / 2), cx, cy), T
