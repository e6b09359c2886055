"""Action geometry: masks, depth and calibration -> grasp (p, theta) and push (p, d). numpy + OpenCV.

Conventions (docs/ARCHITECTURE.md):
- Pixels (u, v): u is the column, v the row, pixel centres at integer coordinates (OpenCV's).
- Image angles are counter-clockwise as seen on screen, from the image +u axis, in degrees,
  normalised to [-90, 90): a gripper's jaw axis has no head or tail, so theta and theta+180 are
  the same grasp.
- Camera frame: x right, y down, z forward along the optical axis (OpenCV / RealSense).
- Robot base frame: z up. `T_base_camera` (4x4) maps camera-frame points to the base frame.
  A grasp's theta in 3-D is the rotation of the jaw axis about the base z axis.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from iga_jax.errors import SafetyRefusal


def normalize_angle(deg: float) -> float:
    """Any angle -> [-90, 90), identifying theta with theta + 180 (a jaw axis, not a heading)."""
    a = (float(deg) + 90.0) % 180.0 - 90.0
    return -90.0 if a >= 90.0 else a


@dataclasses.dataclass(frozen=True)
class RotatedBox:
    center: tuple[float, float]  # (u, v) pixels
    corners: np.ndarray  # [4, 2] (u, v), in cv2.boxPoints order
    short_dir: tuple[float, float]  # unit (du, dv) along the short side, image coordinates (v down)
    short_len: float  # pixels
    long_len: float  # pixels
    angle_deg: float  # tilt of the short side, image convention above, in [-90, 90)


def rotated_box(mask: np.ndarray) -> RotatedBox:
    """cv2.minAreaRect of the mask's pixels, read through its corners.

    OpenCV's own angle changed convention between 4.5.1 and later versions (and width/height
    swap with it), so the short side is found by measuring the box's edges instead.
    """
    m = np.asarray(mask, np.uint8)
    # minAreaRect depends only on the convex hull, so the outer contours' points give the same
    # box as every pixel, at a fraction of the points (a 640x480 mask can hold 100k pixels).
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise SafetyRefusal("the target mask is empty: no pixel to grasp")
    rect = cv2.minAreaRect(np.concatenate(contours))
    corners = cv2.boxPoints(rect).astype(np.float64)
    e0, e1 = corners[1] - corners[0], corners[2] - corners[1]
    l0, l1 = float(np.hypot(*e0)), float(np.hypot(*e1))
    short, s_len, l_len = (e0, l0, l1) if l0 <= l1 else (e1, l1, l0)
    if s_len < 1e-9:
        # A one-pixel-wide mask: the short side is perpendicular to the long one.
        long_v = e1 if l0 <= l1 else e0
        short = np.array([-long_v[1], long_v[0]]) if np.hypot(*long_v) > 0 else np.array([1.0, 0.0])
    unit = short / max(float(np.hypot(*short)), 1e-12)
    angle = normalize_angle(math.degrees(math.atan2(-unit[1], unit[0])))
    return RotatedBox(
        center=(float(rect[0][0]), float(rect[0][1])),
        corners=corners,
        short_dir=(float(unit[0]), float(unit[1])),
        short_len=s_len,
        long_len=l_len,
        angle_deg=angle,
    )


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


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


def deproject(K: Intrinsics, u: float, v: float, z: float) -> np.ndarray:
    """Pixel (u, v) at depth z (metres along the optical axis) -> camera-frame point [3]."""
    return np.array([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], np.float64)


def to_base(T_base_camera: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    return np.asarray(T_base_camera[:3, :3] @ p_cam + T_base_camera[:3, 3], np.float64)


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


def unit(vec: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(vec))
    if not np.isfinite(n) or n < 1e-9:
        raise SafetyRefusal("the push has no direction (its end point equals its start)")
    return np.asarray(vec, np.float64) / n


# --- actions -----------------------------------------------------------------------------------


def grasp_2d(box: RotatedBox, peak: tuple[int, int], pixels_per_metre: float) -> dict:
    """A grasp in image pixels: point, jaw angle, and the object's width across the jaws."""
    return {
        "primitive": "grasp",
        "frame": "image",
        "units": "px",
        "position": [float(peak[0]), float(peak[1])],
        "angle_deg": box.angle_deg,
        "width_px": box.short_len,
        "width_m_estimate": box.short_len / pixels_per_metre,
    }


def grasp_3d(
    box: RotatedBox,
    peak: tuple[int, int],
    depth_m: np.ndarray,
    K: Intrinsics,
    T_base_camera: np.ndarray,
    *,
    radius: int,
    max_depth: float,
    min_valid: int,
    z_offset: float,
) -> dict:
    """A top-down grasp in the base frame: z = h - z_offset, h the surface height at the peak."""
    u, v = peak
    d, n = robust_depth(depth_m, u, v, radius, max_depth)
    if n < min_valid:
        raise SafetyRefusal(f"only {n} valid depth pixels around the grasp point ({u}, {v}); at least {min_valid} needed")
    surface = to_base(T_base_camera, deproject(K, u, v, d))
    h = float(surface[2])
    return {
        "primitive": "grasp",
        "frame": "base",
        "units": "m",
        "position": [float(surface[0]), float(surface[1]), h - z_offset],
        "angle_deg": base_angle(K, T_base_camera, u, v, d, box.short_dir),
        "surface_height": h,
        "width_m": box.short_len * d / K.fx,
        "pixel": [int(u), int(v)],
        "depth": d,
        "valid_depth_pixels": n,
        "image_angle_deg": box.angle_deg,
    }


def push_2d(start: tuple[float, float], end_hint: tuple[float, float], length_m: float, pixels_per_metre: float) -> dict:
    """A straight push in pixels from `start` toward `end_hint`, `length_m` long at the given scale."""
    s = np.asarray(start, np.float64)
    d = unit(np.asarray(end_hint, np.float64) - s)
    length = length_m * pixels_per_metre
    e = s + d * length
    return {
        "primitive": "push",
        "frame": "image",
        "units": "px",
        "start": s.tolist(),
        "direction": d.tolist(),
        "length": float(length),
        "end": e.tolist(),
        "length_m": float(length_m),
    }


def push_3d(
    start: tuple[int, int],
    end_hint: tuple[float, float],
    depth_m: np.ndarray,
    K: Intrinsics,
    T_base_camera: np.ndarray,
    *,
    radius: int,
    max_depth: float,
    min_valid: int,
    z_offset: float,
    length_m: float,
) -> dict:
    """A straight, horizontal push in the base frame, `length_m` long, toward the planner's end point.

    The end pixel is taken at the start's depth, so only its direction matters: the push
    keeps the tip at one height (parallel to the table) whatever surface the end pixel shows.
    """
    u, v = start
    d, n = robust_depth(depth_m, u, v, radius, max_depth)
    if n < min_valid:
        raise SafetyRefusal(f"only {n} valid depth pixels around the push start ({u}, {v}); at least {min_valid} needed")
    s = to_base(T_base_camera, deproject(K, u, v, d))
    e_ray = to_base(T_base_camera, deproject(K, end_hint[0], end_hint[1], d))
    delta = e_ray - s
    delta[2] = 0.0
    direction = unit(delta)
    p0 = s.copy()
    p0[2] -= z_offset
    p1 = p0 + direction * length_m
    return {
        "primitive": "push",
        "frame": "base",
        "units": "m",
        "start": p0.tolist(),
        "direction": direction.tolist(),
        "length": float(length_m),
        "end": p1.tolist(),
        "surface_height": float(s[2]),
        "pixel_start": [int(u), int(v)],
        "pixel_end_hint": [float(end_hint[0]), float(end_hint[1])],
        "depth": d,
        "valid_depth_pixels": n,
    }
