"""The camera as the controller uses it: the one pinhole model (iga_jax/camera.py: intrinsics,
projection, deprojection, the base transform), and what depth adds to it on the robot: a robust
depth under a pixel, a supported base-frame point, an image direction as a base-frame angle."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from iga_jax.camera import Intrinsics, deproject, project, to_base
from iga_jax.errors import SafetyRefusal
from iga_jax.geometry import normalize_angle

__all__ = ["DepthFrame", "Intrinsics", "base_angle", "deproject", "project", "robust_depth", "supported_point", "to_base"]


def robust_depth(depth_m: np.ndarray, u: int, v: int, radius: int, max_depth: float) -> tuple[float, int]:
    """Median of the valid depths (finite, > 0, <= max_depth) in a (2r+1)^2 window around (u, v).

    RealSense depth has zeros (no return) and holes at edges; a median of the valid pixels
    ignores both, and the count lets the caller refuse a point with too little support.
    """
    h, w = depth_m.shape
    v0, v1, u0, u1 = max(v - radius, 0), min(v + radius + 1, h), max(u - radius, 0), min(u + radius + 1, w)
    win = np.asarray(depth_m[v0:v1, u0:u1], np.float64)
    valid = win[np.isfinite(win) & (win > 0) & (win <= max_depth)]
    if valid.size == 0:
        return float("nan"), 0
    return float(np.median(valid)), int(valid.size)


def base_angle(K: Intrinsics, T: np.ndarray, u: float, v: float, z: float, direction: tuple[float, float]) -> float:
    """The image direction `direction` at pixel (u, v), depth z, as a rotation about the base z axis."""
    du, dv = direction
    step = 10.0  # pixels; the direction is linear in the step for a pinhole camera
    a = to_base(T, deproject(K, u - du * step, v - dv * step, z))
    b = to_base(T, deproject(K, u + du * step, v + dv * step, z))
    d = b - a
    if math.hypot(d[0], d[1]) < 1e-12:
        raise SafetyRefusal("the jaw axis is parallel to the base z axis: the camera looks along the table")
    return normalize_angle(math.degrees(math.atan2(d[1], d[0])))


@dataclasses.dataclass(frozen=True)
class DepthFrame:
    """One depth image with its camera, and what makes a pixel's depth count (the safety file's
    depth_window_px, max_depth_m, min_valid_depth_pixels): what every 3-D action is measured in."""

    depth_m: np.ndarray  # [H, W] metres; 0 or non-finite: no reading
    K: Intrinsics
    T_base_camera: np.ndarray  # [4, 4]
    radius: int  # robust_depth's window: (2 radius + 1)^2 pixels
    max_depth: float  # metres; farther readings are not valid
    min_valid: int  # valid pixels a point needs in its window

    def depth_at(self, u: int, v: int) -> tuple[float, int]:
        """robust_depth at (u, v): (median valid depth, valid pixels)."""
        return robust_depth(self.depth_m, u, v, self.radius, self.max_depth)


def supported_point(frame: DepthFrame, pixel: tuple[int, int], what: str) -> tuple[np.ndarray, float, int]:
    """(base-frame surface point, depth, valid pixels) at `pixel`, refusing a point with too little depth support."""
    u, v = pixel
    d, n = frame.depth_at(u, v)
    if n < frame.min_valid:
        raise SafetyRefusal(f"only {n} valid depth pixels around the {what} ({u}, {v}); at least {frame.min_valid} needed "
                            f"(limit min_valid_depth_pixels)")
    return to_base(frame.T_base_camera, deproject(frame.K, u, v, d)), d, n
