"""The action records: a grasp or a push, in image pixels (2-D) or in the robot base frame (3-D,
the paper's rule: the target's rotated box and the depth under the map's peak)."""

from __future__ import annotations

import numpy as np

from iga_jax import geometry as shared_geometry
from iga_jax.deploy.geometry.camera import (
    DepthFrame,
    base_angle,
    deproject,
    supported_point,
    to_base,
)
from iga_jax.errors import SafetyRefusal
from iga_jax.geometry import RotatedBox


def rotated_box(mask: np.ndarray) -> RotatedBox:
    """The target's rotated box (iga_jax.geometry); an empty mask is a refusal."""
    box = shared_geometry.rotated_box(mask)
    if box is None:
        raise SafetyRefusal("the target mask is empty: no pixel to grasp")
    return box


def unit(vec: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(vec))
    if not np.isfinite(n) or n < 1e-9:
        raise SafetyRefusal("the push has no direction (its end point equals its start)")
    return np.asarray(vec, np.float64) / n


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
    frame: DepthFrame,
    *,
    z_offset: float,
) -> dict:
    """A top-down grasp in the base frame: z = h - z_offset, h the surface height at the peak."""
    u, v = peak
    surface, d, n = supported_point(frame, peak, "grasp point")
    h = float(surface[2])
    return {
        "primitive": "grasp",
        "frame": "base",
        "units": "m",
        "position": [float(surface[0]), float(surface[1]), h - z_offset],
        "angle_deg": base_angle(frame.K, frame.T_base_camera, u, v, d, box.short_dir),
        "surface_height": h,
        "width_m": box.short_len * d / frame.K.fx,
        "pixel": [int(u), int(v)],
        "depth": d,
        "valid_depth_pixels": n,
        "image_angle_deg": box.angle_deg,
    }


def _push_line(frame: str, units: str, start: np.ndarray, direction: np.ndarray, length: float) -> dict:
    """The fields every push record starts with: its frame and units, and the line from `start`
    along the unit `direction`, `length` long."""
    return {"primitive": "push", "frame": frame, "units": units, "start": start.tolist(), "direction": direction.tolist(),
            "length": float(length), "end": (start + direction * length).tolist()}


def push_2d(start: tuple[float, float], end_hint: tuple[float, float], length_m: float, pixels_per_metre: float) -> dict:
    """A straight push in pixels from `start` toward `end_hint`, `length_m` long at the given scale."""
    s = np.asarray(start, np.float64)
    d = unit(np.asarray(end_hint, np.float64) - s)
    length = length_m * pixels_per_metre
    return {**_push_line("image", "px", s, d, length), "length_m": float(length_m)}


def push_3d(
    start: tuple[int, int],
    end_hint: tuple[float, float],
    frame: DepthFrame,
    *,
    z_offset: float,
    length_m: float,
    end_is_place: bool = False,
) -> dict:
    """A straight, horizontal push in the base frame, `length_m` long, toward the planner's end point.

    Only the end point's direction matters: the push keeps the tip at one height (parallel to the
    table). A synthetic end pixel (a direction word: the start moved across the image) is taken at
    the start's depth. With `end_is_place` (the end pixel is a place in the scene: the goal
    object's box centre, an LLM's end point) it is taken at the depth the camera measures there:
    the same pixel at the start's depth is another point on its ray, and with an oblique camera the
    direction to it can be 30-55 deg off the direction to the goal (measured on the evaluation
    scenes). Without enough depth there, the start's depth is used.
    """
    u, v = start
    s, d, n = supported_point(frame, start, "push start")
    d_end = d
    if end_is_place:
        h, w = np.asarray(frame.depth_m).shape
        ue, ve = int(round(end_hint[0])), int(round(end_hint[1]))
        if 0 <= ue < w and 0 <= ve < h:
            de, ne = frame.depth_at(ue, ve)
            d_end = de if ne >= frame.min_valid else d
    e_ray = to_base(frame.T_base_camera, deproject(frame.K, end_hint[0], end_hint[1], d_end))
    delta = e_ray - s
    delta[2] = 0.0
    direction = unit(delta)
    p0 = s.copy()
    p0[2] -= z_offset
    return {
        **_push_line("base", "m", p0, direction, length_m),
        "surface_height": float(s[2]),
        "pixel_start": [int(u), int(v)],
        "pixel_end_hint": [float(end_hint[0]), float(end_hint[1])],
        "depth": d,
        "valid_depth_pixels": n,
    }
