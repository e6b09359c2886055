"""Action geometry: masks, depth and calibration -> grasp (p, theta) and push (p, d). numpy + OpenCV.

Conventions (docs/ARCHITECTURE.md):
- Pixels and image angles: iga_jax/geometry.py, the one convention for labels and actions
  (counter-clockwise on screen from +u, an axis wrapped to [-90, 90)); the rotated box is there too.
- Camera frame: x right, y down, z forward along the optical axis (OpenCV / RealSense).
- Robot base frame: z up. `T_base_camera` (4x4) maps camera-frame points to the base frame.
  A grasp's theta in 3-D is the rotation of the jaw axis about the base z axis.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from iga_jax import geometry as shared_geometry
from iga_jax.errors import SafetyRefusal
from iga_jax.geometry import RotatedBox, normalize_angle


def rotated_box(mask: np.ndarray) -> RotatedBox:
    """The target's rotated box (iga_jax.geometry); an empty mask is a refusal."""
    box = shared_geometry.rotated_box(mask)
    if box is None:
        raise SafetyRefusal("the target mask is empty: no pixel to grasp")
    return box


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


def project(K: Intrinsics, T_base_camera: np.ndarray, p_base) -> np.ndarray:
    """Base-frame point [3] -> pixel (u, v) [2] (the inverse of deproject + to_base)."""
    R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
    pc = R.T @ (np.asarray(p_base, np.float64) - t)
    z = max(float(pc[2]), 1e-9)
    return np.array([K.fx * pc[0] / z + K.cx, K.fy * pc[1] / z + K.cy])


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


def supported_point(depth_m: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray, pixel: tuple[int, int], what: str, *,
                    radius: int, max_depth: float, min_valid: int) -> tuple[np.ndarray, float, int]:
    """(base-frame surface point, depth, valid pixels) at `pixel`, refusing a point with too little depth support."""
    u, v = pixel
    d, n = robust_depth(depth_m, u, v, radius, max_depth)
    if n < min_valid:
        raise SafetyRefusal(f"only {n} valid depth pixels around the {what} ({u}, {v}); at least {min_valid} needed "
                            f"(limit min_valid_depth_pixels)")
    return to_base(T_base_camera, deproject(K, u, v, d)), d, n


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
    surface, d, n = supported_point(depth_m, K, T_base_camera, peak, "grasp point", radius=radius, max_depth=max_depth, min_valid=min_valid)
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
    s, d, n = supported_point(depth_m, K, T_base_camera, start, "push start", radius=radius, max_depth=max_depth, min_valid=min_valid)
    d_end = d
    if end_is_place:
        h, w = np.asarray(depth_m).shape
        ue, ve = int(round(end_hint[0])), int(round(end_hint[1]))
        if 0 <= ue < w and 0 <= ve < h:
            de, ne = robust_depth(depth_m, ue, ve, radius, max_depth)
            d_end = de if ne >= min_valid else d
    e_ray = to_base(T_base_camera, deproject(K, end_hint[0], end_hint[1], d_end))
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


# --- a top-down height map: the metric view the map-based grasp rule and the push planner use ---

HEIGHT_MAP_RES_M = 0.0025  # cell size; the camera's pixels are about 1-2 mm on the table at 0.8 m
HEIGHT_MAP_HALF_M = 0.16  # the map covers +-16 cm around its centre: a push's 13 cm line fits


@dataclasses.dataclass(frozen=True)
class HeightMap:
    """Surface height (base z, metres) over a square grid of the table around a point.

    Cell (i, j) covers x = x0 + (j + 0.5) * res, y = y0 + (i + 0.5) * res. Cells no depth pixel
    fell in are filled (height_map): an object's top face is seen from any oblique camera, so what
    occupies the table is known even where its side hides the table behind it.
    """

    x0: float
    y0: float
    res: float
    height: np.ndarray  # [n, n] float64
    known: np.ndarray  # [n, n] bool: some depth pixel fell in the cell
    ground: float  # the table's height (table_level: its fitted plane at the map's centre; the map is levelled to it)
    noise: float = 0.0  # RMS (m) of the table's cells about `ground`: 0 for exact depth (noise_tol)

    def cell(self, xy) -> tuple[float, float]:
        """(row, col) as floats of a base-frame (x, y)."""
        return (float(xy[1]) - self.y0) / self.res - 0.5, (float(xy[0]) - self.x0) / self.res - 0.5

    def xy(self, row: float, col: float) -> np.ndarray:
        return np.array([self.x0 + (col + 0.5) * self.res, self.y0 + (row + 0.5) * self.res])

    def sample(self, xy: np.ndarray) -> np.ndarray:
        """Heights at base-frame points [N, 2] (nearest cell; outside the map: the ground)."""
        xy = np.atleast_2d(xy)
        j = np.floor((xy[:, 0] - self.x0) / self.res).astype(int)
        i = np.floor((xy[:, 1] - self.y0) / self.res).astype(int)
        n = self.height.shape[0]
        ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
        out = np.full(len(xy), self.ground)
        out[ok] = self.height[i[ok], j[ok]]
        return out


def base_points(depth_m: np.ndarray, K: Intrinsics, T_base_camera: np.ndarray, max_depth: float, around=None) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points [N, 3] of the valid depth pixels, and their flat pixel indices [N].

    around = (base point [3], half): only the pixels whose rays can reach the box of +-half (and
    +-0.5 m in z) around the point, the image crop a height map of that box needs.
    """
    z = np.asarray(depth_m)
    h, w = z.shape
    u0, u1, v0, v1 = 0, w, 0, h
    if around is not None:
        c, half = np.asarray(around[0], np.float64), float(around[1])
        corners = [c + [sx * half, sy * half, sz * 0.5] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
        cam = np.array([R.T @ (q - t) for q in corners])
        if (cam[:, 2] > 1e-3).all():
            uv = np.stack([K.fx * cam[:, 0] / cam[:, 2] + K.cx, K.fy * cam[:, 1] / cam[:, 2] + K.cy], 1)
            u0, v0 = (max(0, int(np.floor(x)) - 1) for x in uv.min(0))
            u1, v1 = min(w, int(np.ceil(uv[:, 0].max())) + 2), min(h, int(np.ceil(uv[:, 1].max())) + 2)
    crop = np.asarray(z[v0:v1, u0:u1], np.float32)
    ok = np.isfinite(crop) & (crop > 0) & (crop <= max_depth)
    vv, uu = np.nonzero(ok)
    zz = crop[vv, uu]
    uu, vv = uu + u0, vv + v0
    x = (uu.astype(np.float32) - np.float32(K.cx)) * zz / np.float32(K.fx)
    y = (vv.astype(np.float32) - np.float32(K.cy)) * zz / np.float32(K.fy)
    # Component-wise rather than an [N,3] @ [3,3] matmul: BLAS threads on a busy machine made that
    # the slowest step of the controller (measured: 0.2 s against a few ms).
    R, t = T_base_camera[:3, :3], T_base_camera[:3, 3]
    out = np.empty((zz.size, 3), np.float64)
    for i in range(3):
        out[:, i] = R[i, 0] * x + R[i, 1] * y + R[i, 2] * zz + t[i]
    return out, vv.astype(np.int64) * w + uu


def height_map(points: np.ndarray, centre_xy, *, res: float = HEIGHT_MAP_RES_M, half: float = HEIGHT_MAP_HALF_M) -> HeightMap:
    """The highest point per cell of `points` [N, 3] in a square of +-`half` around `centre_xy`."""
    n = int(round(2 * half / res))
    x0, y0 = float(centre_xy[0]) - half, float(centre_xy[1]) - half
    j = np.floor((points[:, 0] - x0) / res).astype(np.int64)
    i = np.floor((points[:, 1] - y0) / res).astype(np.int64)
    ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    h = np.full(n * n, -np.inf)
    np.maximum.at(h, i[ok] * n + j[ok], points[ok, 2])
    h = h.reshape(n, n)
    known = np.isfinite(h)
    rr, cc = np.nonzero(known)
    ground, noise, tilt = table_level(h[known], np.stack([(cc + 0.5) * res - half, (rr + 0.5) * res - half], 1))
    if math.hypot(*tilt) > TABLE_TILT_MIN:
        # The table is flat and level in the base frame: a tilt of its cells is the hand-eye
        # calibration's rotation error (0.2 deg tilts 16 cm by 0.6 mm), levelled out about the map's
        # centre so that what stands on the table is measured from the table beneath it.
        yy, xx = np.mgrid[0:n, 0:n]
        h = h - (tilt[0] * ((xx + 0.5) * res - half) + tilt[1] * ((yy + 0.5) * res - half))
    # Unknown cells inside a seen surface (at least 3 of their 8 neighbours seen: sampling holes)
    # take their highest neighbour; the rest (beside a wall, in a shadow) are the table: an
    # object's top face is seen from an oblique camera, so filling more would only fatten objects.
    k = np.ones((3, 3), np.uint8)
    grown = cv2.dilate(np.where(known, h, -1e3).astype(np.float32), k)
    seen = cv2.filter2D(known.astype(np.float32), -1, k.astype(np.float32), borderType=cv2.BORDER_CONSTANT)
    h = np.where(known, h, np.where(seen >= 3, grown, ground))
    return HeightMap(x0, y0, res, h.astype(np.float64), known, ground, noise)


TABLE_BAND_M = 0.003  # cells within this of the table's plane (or NOISE_SIGMAS noise RMS) are the table's
TABLE_FIT_BAND_MIN = 0.001  # ... then within this (or NOISE_SIGMAS RMS) of the plane fitted
TABLE_TILT_MIN = 3e-4  # rad (0.02 deg: 0.05 mm over the map): a smaller tilt is left as it is (exact depth has none)


def table_level(heights: np.ndarray, xy: np.ndarray | None = None) -> tuple[float, float, tuple[float, float]]:
    """(the table's height at xy = 0, the RMS of its cells about its plane, the plane's slope
    (dz/dx, dz/dy)) from the known cells' heights [N] at their offsets `xy` [N, 2] from the map's centre.

    Starting at a low percentile (the table is most of a map around one object, and nothing is
    below it), a plane through the cells within the band around the current one (TABLE_BAND_M,
    then TABLE_FIT_BAND_MIN or NOISE_SIGMAS RMS) (least squares,
    or the median level without `xy`), and the robust spread (1.4826 MAD) of those cells about
    it, three times over. With exact depth every table cell has one height: the level is that
    height, the slope and the spread 0. With a real camera's noise the low percentile sits ~1.3
    RMS below the table's typical cell, and landing checks compared against it would read the
    table's noise as surfaces standing on it."""
    hs = np.asarray(heights, np.float64)
    if hs.size == 0:
        return 0.0, 0.0, (0.0, 0.0)
    level, slope, spread = float(np.percentile(hs, 10)), np.zeros(2), 0.0
    A = None if xy is None else np.c_[np.ones(len(hs)), np.asarray(xy, np.float64)]
    for it in range(3):
        plane = level if A is None else A @ np.r_[level, slope]
        # After the first pass the band is the table's own noise: a 3 mm blade lying on it stays out
        # of the fit (exact depth: 1 mm), or it would tilt the plane toward itself.
        band = TABLE_BAND_M if it == 0 else max(TABLE_FIT_BAND_MIN, NOISE_SIGMAS * spread)
        sel = np.abs(hs - plane) <= band
        if sel.sum() < 3:
            break
        if A is None:
            level = float(np.median(hs[sel]))
        else:
            coef = np.linalg.lstsq(A[sel], hs[sel], rcond=None)[0]
            level, slope = float(coef[0]), coef[1:]
        plane = level if A is None else A @ np.r_[level, slope]
        spread = 1.4826 * float(np.median(np.abs(hs[sel] - (plane if A is None else plane[sel]))))
    return level, spread, (float(slope[0]), float(slope[1]))


# A map cell is known to about its noise RMS, and a check compares the highest of the tens of cells
# under a finger (or the fingers' footprint) against a level: the largest of 40 cells of Gaussian
# noise exceeds 3.5 RMS with probability ~1%. So a height margin of a landing check is at least
# this many RMS of the map's noise (HeightMap.noise), never below its exact-depth value.
NOISE_SIGMAS = 3.5


def noise_tol(hm: HeightMap, margin: float) -> float:
    """A height margin of `margin` metres (exact depth), widened to NOISE_SIGMAS x the map's noise."""
    return max(margin, NOISE_SIGMAS * hm.noise)


# --- the map-based grasp rule ---------------------------------------------------------------------

GRASP_MARGINS_M = (0.01, 0.007, 0.004)  # opening beyond the part's width, each side: the widest that fits first
GRASP_CLEARANCE_M = 0.001  # a finger's landing spot must be this much below the fingertips
GRASP_BITES_M = (0.015, 0.01, 0.007, 0.004, 0.0025)  # shallower bites tried (after z_offset) when a finger has no room
# The lowest fingertip height above the measured table. A flat part (a 4 mm scissors blade) is
# picked the way a real 2-finger gripper does it: fingertips down to the table (a guarded,
# force-limited descent; the rubber pads give a millimetre) and closed sliding on it. At 2 mm
# the pads covered half a 4 mm blade's side and rode over it (docs/EVAL.md "The gripper").
GRASP_TABLE_CLEARANCE_M = 0.0005
GRASP_HEIGHT_TOL_M = 0.004  # what rises less than this above the fingertips is not between the jaws
# Both contact normals within this angle of the jaw axis: the squeeze holds for pad friction
# mu >= tan(25 deg) = 0.47 (rubber-like pads on plastic or ceramic: 0.5-1). A chord off a round
# part's centre fails it: the pads' squeeze pushes the part out sideways (a bottle slides out).
GRASP_FRICTION_CONE_DEG = 25.0


@dataclasses.dataclass(frozen=True)
class RegionCells:
    """Where the affordance region lies on the height map."""

    any: np.ndarray  # [n, n] bool: some region pixel fell in the cell
    top: np.ndarray  # [n, n] bool: the cell's highest surface is the region's (within 2 mm)
    score: np.ndarray  # [n, n] float: the highest affordance of the region's pixels in the cell (0 elsewhere)


def region_cells(hm: HeightMap, points: np.ndarray, in_region: np.ndarray, aff_values: np.ndarray) -> RegionCells:
    n = hm.height.shape[0]
    rp = points[in_region]
    j = np.floor((rp[:, 0] - hm.x0) / hm.res).astype(np.int64)
    i = np.floor((rp[:, 1] - hm.y0) / hm.res).astype(np.int64)
    ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    idx = i[ok] * n + j[ok]
    hr = np.full(n * n, -np.inf)
    np.maximum.at(hr, idx, rp[ok, 2])
    sc = np.zeros(n * n)
    np.maximum.at(sc, idx, aff_values[in_region][ok].astype(np.float64))
    hr, sc = hr.reshape(n, n), sc.reshape(n, n)
    anyc = np.isfinite(hr)
    return RegionCells(anyc, anyc & hm.known & (hr >= hm.height - noise_tol(hm, 0.002)), sc)


def best_point(hm: HeightMap, rc: RegionCells) -> tuple[np.ndarray, float]:
    """The region's best grasp point and the part's local top there.

    The point is deep inside the region's footprint on the table (distance transform of the cells
    the region covers), the highest-affordance cell among the deepest: the middle of a handle
    bar, of a rim's wall, of a cap, rather than an edge. The local top is the median height of the
    cells around it whose top surface is the region's (1 cm, widened to 3 cm when another part
    covers it, as a cap covers a bottle's neck).
    """
    fp = cv2.morphologyEx(rc.any.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    if not fp.any():
        raise SafetyRefusal("the affordance region has no depth pixel: nothing to grasp")
    dt = cv2.distanceTransform(np.pad(fp, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    deep = dt >= 0.8 * float(dt.max())
    r, c = np.unravel_index(int(np.argmax(np.where(deep, rc.score + 1e-6, -1.0))), dt.shape)
    xy = hm.xy(r, c)
    return xy, local_top(hm, rc, xy)


@dataclasses.dataclass(frozen=True)
class JawFit:
    """One jaw direction at one fingertip height, measured on the height map."""

    angle_deg: float  # the jaw axis about base z, in [-90, 90)
    z_tip: float  # fingertip height
    width_m: float  # what the jaws must enclose along the axis, at that height
    centre_xy: np.ndarray  # the middle of what they enclose (the grasp point)
    opening_m: float
    finger_top_m: tuple[float, float]  # the highest surface under each finger's landing spot
    ok: bool
    why: str


def _run_extent(profile: np.ndarray, ts: np.ndarray, occupied_thr: float, max_gap: int = 1) -> tuple[int, int] | None:
    """Sample indices [a, b] of the occupied run (profile > thr) through t = 0, gaps of <= max_gap samples bridged."""
    occ = profile > occupied_thr
    i0 = int(np.argmin(np.abs(ts)))
    if not occ[i0]:
        near = np.flatnonzero(occ[max(i0 - 2, 0) : i0 + 3])
        if near.size == 0:
            return None
        i0 = max(i0 - 2, 0) + int(near[0])

    def walk(step: int) -> int:
        i, last, gap = i0, i0, 0
        while 0 <= i + step < len(occ):
            i += step
            if occ[i]:
                last, gap = i, 0
            else:
                gap += 1
                if gap > max_gap:
                    break
        return last

    return walk(-1), walk(1)


def _cells_at(hm: HeightMap, mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    n = mask.shape[0]
    j = np.floor((xy[:, 0] - hm.x0) / hm.res).astype(int)
    i = np.floor((xy[:, 1] - hm.y0) / hm.res).astype(int)
    ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    out = np.zeros(len(xy), bool)
    out[ok] = mask[i[ok], j[ok]]
    return out


GRASP_REGION_REACH_M = 0.005  # a pad's first touch this close to the region counts as on it (fit_jaws) ...
GRASP_REGION_STEP_M = 0.002  # ... on a surface at most this much above the part's local top


def _grown(mask: np.ndarray, res: float) -> np.ndarray:
    """`mask` grown by GRASP_REGION_REACH_M on a map of cell size `res`."""
    r = int(round(GRASP_REGION_REACH_M / res))
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def fit_jaws(hm: HeightMap, point_xy, z_tip: float, angle_deg: float, gripper, part_top: float | None = None, region_top: np.ndarray | None = None) -> JawFit:
    """Measure a top-down grasp at `point_xy` with the jaw axis at `angle_deg`, fingertips at `z_tip`.

    Along the axis, everything taller than the fingertips that touches the point is what the jaws
    must enclose; its extent is the part's local width there, and with `region_top` both of its
    ends must be the region's surface (the pads touch the instructed part first, not a cap over a
    neck), or within GRASP_REGION_REACH_M of it no higher than `part_top`. The opening is that width plus the widest margin of GRASP_MARGINS_M that fits the
    stroke; each finger's landing spot (finger thickness along the axis, finger width across it)
    must be lower than the fingertips, or the finger would land on it.
    """
    a = math.radians(angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    n = np.array([-d[1], d[0]])
    p = np.asarray(point_xy, np.float64)
    ang = normalize_angle(angle_deg)
    step = hm.res / 2
    reach = gripper.stroke_m / 2 + gripper.finger_thickness_m + 0.01
    ts = np.arange(-reach, reach + step / 2, step)
    line = p[None, :] + ts[:, None] * d[None, :]
    profile = hm.sample(line)
    # A thin part (a 4 mm blade, fingertips just above the table) counts above half its height.
    tol = _height_tol(part_top, z_tip)
    ext = _run_extent(profile, ts, z_tip + tol)
    if ext is None:
        return JawFit(ang, z_tip, 0.0, p, 0.0, (math.nan, math.nan), False, "nothing at the point rises above the fingertips")
    i_lo, i_hi = ext
    lo, hi = float(ts[i_lo]) - step / 2, float(ts[i_hi]) + step / 2
    width = hi - lo
    centre = p + d * (lo + hi) / 2
    if width + 2 * GRASP_MARGINS_M[-1] > gripper.stroke_m or i_lo == 0 or i_hi == len(ts) - 1:
        return JawFit(ang, z_tip, width, centre, gripper.stroke_m, (math.nan, math.nan), False,
                      f"{width * 100:.1f} cm wide at the fingertips' height, more than the {gripper.stroke_m * 100:.1f} cm stroke less margins")
    if region_top is not None:
        k = 3  # samples (3.75 mm) in from each end: the pads' first touch, past a filled edge cell
        run = line[i_lo : i_hi + 1]
        on = _cells_at(hm, region_top, run)
        if part_top is not None and not (on[:k].any() and on[-k:].any()):
            # A map's region is never exactly the part: a blob narrower than a bowl's 1.2 cm wall or a
            # handle's bar leaves the edges the pads touch just outside it, on the same surface. So
            # within GRASP_REGION_REACH_M of the region a touch counts as on it where the surface is
            # no higher than the part's own top: never a cap standing over the shoulder it covers.
            # (Only when the region alone fails: the dilation is the only cost here.)
            near = _cells_at(hm, _grown(region_top, hm.res), run) & (profile[i_lo : i_hi + 1] <= part_top + noise_tol(hm, GRASP_REGION_STEP_M))
            on = on | near
        if not on[:k].any() or not on[-k:].any():
            return JawFit(ang, z_tip, width, centre, 0.0, (math.nan, math.nan), False, "the pads would touch another part first")
    half_w = gripper.finger_width_m / 2
    # Under a real camera's noise the landing spot's highest cell reads the table's noise: the
    # clearance below the fingertips and the table's own tolerance both widen with it (noise_tol).
    clearance = noise_tol(hm, GRASP_CLEARANCE_M)
    best = None
    for margin in GRASP_MARGINS_M:
        opening = width + 2 * margin
        if opening > gripper.stroke_m:
            continue
        tops = []
        for side in (-1.0, 1.0):
            along = np.arange(opening / 2, opening / 2 + gripper.finger_thickness_m + step / 2, step)
            across = np.arange(-half_w, half_w + step / 2, step)
            A, C = np.meshgrid(along, across)
            pts = centre[None, :] + side * A.reshape(-1, 1) * d[None, :] + C.reshape(-1, 1) * n[None, :]
            tops.append(float(hm.sample(pts).max()))
        # The table itself is no obstacle for fingertips held just above it.
        fit = JawFit(ang, z_tip, width, centre, opening, (tops[0], tops[1]), max(tops) < max(z_tip - clearance, hm.ground + noise_tol(hm, 0.001)), "")
        if fit.ok:
            # The palm sits finger_length above the fingertips and spans the fingers' travel: what
            # stands taller between or beside the jaws (a bottle's cap over its shoulder) it would hit.
            span = np.arange(-(gripper.stroke_m / 2 + gripper.finger_thickness_m), gripper.stroke_m / 2 + gripper.finger_thickness_m + step / 2, step)
            A, C = np.meshgrid(span, np.arange(-half_w, half_w + step / 2, step))
            palm_top = float(hm.sample(centre[None, :] + A.reshape(-1, 1) * d[None, :] + C.reshape(-1, 1) * n[None, :]).max())
            if palm_top >= z_tip + gripper.finger_length_m - clearance:
                return dataclasses.replace(fit, ok=False, why=f"the palm would hit a surface {palm_top * 100:.1f} cm high")
            return dataclasses.replace(fit, why="clear")
        best = best or fit
    assert best is not None
    return dataclasses.replace(best, why=f"a finger would land on a surface {max(best.finger_top_m) * 100:.1f} cm high (fingertips at {z_tip * 100:.1f} cm)")


def occupancy_gradient(hm: HeightMap, z_tip: float, tol: float) -> np.ndarray:
    """[2, n, n] (d/dx, d/dy) of the smoothed occupancy (height above z_tip + tol) at the fingertips'
    height: at a part's outline it points into the part, along the outline's inward normal."""
    occ = (hm.height > z_tip + tol).astype(np.float32)
    blur = cv2.GaussianBlur(occ, (5, 5), 1.2)
    return np.stack([cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)])


GRASP_PAD_LINES_FRAC = 0.4  # antipodal() also checks the lines this fraction of the pad's width to either side


def antipodal(hm: HeightMap, fit: JawFit, grad: np.ndarray, cone_deg: float = GRASP_FRICTION_CONE_DEG, *, occupied_thr: float | None = None,
              pad_width_m: float = 0.0) -> bool:
    """Whether the part's outline at both ends of the jaws' run faces the pads: its inward normal
    within `cone_deg` of the closing direction (the friction cone of the pads).

    With `occupied_thr` (the fingertips' height plus the tolerance fit_jaws used) and the pads'
    width, the part must also face the pads beside the jaw axis: on the lines GRASP_PAD_LINES_FRAC
    of the width to either side, where the part reaches them, each end of the run may recede from
    the centre line's by at most off x tan(cone) (plus a cell: the grid). A pad is a face, not a
    point: across a box's corner the centre line meets the corner's tip, whose blurred normal is the
    diagonal (it passes), but 8 mm beside it the edges are 8 mm back (45 deg): the squeeze turns
    the box and slips. A bar or a round part recedes far less (a 3.5 cm radius: 0.9 mm at 8 mm)."""
    a = math.radians(fit.angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    nrm = np.array([-d[1], d[0]])
    n = grad.shape[1]
    for side in (-1.0, 1.0):
        q = fit.centre_xy + side * d * fit.width_m / 2
        r, c = (int(round(x)) for x in hm.cell(q))
        if not (0 <= r < n and 0 <= c < n):
            return False
        g = grad[:, r, c].astype(np.float64)
        norm = float(np.hypot(*g))
        if norm < 1e-6 or float(g @ (-side * d)) / norm < math.cos(math.radians(cone_deg)):
            return False
    if occupied_thr is None or pad_width_m <= 0:
        return True
    step = hm.res / 2
    half = fit.width_m / 2 + 2 * hm.res
    ts = np.arange(-half, half + step / 2, step)
    off = GRASP_PAD_LINES_FRAC * pad_width_m
    allowed = off * math.tan(math.radians(cone_deg)) + hm.res
    for sgn in (-1.0, 1.0):
        c = fit.centre_xy + nrm * sgn * off
        ext = _run_extent(hm.sample(c[None, :] + ts[:, None] * d[None, :]), ts, occupied_thr)
        if ext is None:
            continue  # the part does not reach this side of the pad (a bar's end): nothing to slip on
        lo, hi = float(ts[ext[0]]) - step / 2, float(ts[ext[1]]) + step / 2
        if lo - (-fit.width_m / 2) > allowed or fit.width_m / 2 - hi > allowed:
            return False
    return True


def _height_tol(part_top: float | None, z_tip: float) -> float:
    return GRASP_HEIGHT_TOL_M if part_top is None else min(GRASP_HEIGHT_TOL_M, max(0.0005, (part_top - z_tip) / 2))


def _narrowest(good: list[JawFit], res: float) -> JawFit:
    # The narrowest (measured to half a cell). Near the normal of a wall the width changes by less
    # than that over a range of angles, so take the middle of that range (the mean of the axes, as
    # doubled angles): the direction straight across the part.
    q = min(round(f.width_m / (res / 2)) for f in good)
    narrow = [f for f in good if round(f.width_m / (res / 2)) == q]
    two = np.radians([2 * f.angle_deg for f in narrow])
    mid = 0.5 * math.degrees(math.atan2(float(np.sin(two).sum()), float(np.cos(two).sum())))
    return min(narrow, key=lambda f: (abs(normalize_angle(f.angle_deg - mid)), max(f.finger_top_m)))


def plan_map_grasp(hm: HeightMap, point_xy, part_top: float, gripper, *, z_offset: float, region_top: np.ndarray | None = None, angles: int = 36) -> JawFit:
    """The map rule: at the map's best point, the jaw axis across the part's narrowest local width
    that both fingers can reach, fingertips `z_offset` below the part's local top (shallower bites
    of GRASP_BITES_M when a finger has no room, never below the table). Refuses with the reason.

    Among the fits that close, the narrowest whose contacts are antipodal (`antipodal`) is taken:
    on a round part off its axis, a chord near the centre (the narrowest chord, across the radius,
    would squeeze the part out sideways). When none at the point is, the point moves to the middle
    of the part across the narrowest fit (the midpoint of its run along the perpendicular; on a
    round part, the centre, where every chord is a diameter). Only when that finds none either is
    the narrowest fit taken as it is."""
    return _grasp_at(hm, point_xy, part_top, gripper, z_offset=z_offset, region_top=region_top, angles=angles)[0]


def _grasp_at(hm: HeightMap, point_xy, part_top: float, gripper, *, z_offset: float, region_top: np.ndarray | None, angles: int) -> tuple[JawFit, bool]:
    """plan_map_grasp's fit and whether it is antipodal (held); raises SafetyRefusal when none closes."""
    floor = hm.ground + GRASP_TABLE_CLEARANCE_M
    offsets = [z_offset] + [o for o in GRASP_BITES_M if o < z_offset]
    first_fail = None
    tried: set[int] = set()
    for off in offsets:
        z_tip = max(part_top - off, floor)
        # Every bite is tried, shallowest last, even after one reached the table: a part lower than
        # the 2 cm bite (a 1.7 cm handle) with a low surface beside it (its own 4 mm head, a flat
        # neighbour) is closed on from higher fingertips that pass over that surface. (A break here
        # once refused such a handle after the table-level try.) Bites that all reach the table are one.
        key = round(z_tip / 1e-4)
        if key in tried:
            continue
        tried.add(key)
        fits = [fit_jaws(hm, point_xy, z_tip, -90.0 + 180.0 * k / angles, gripper, part_top, region_top) for k in range(angles)]
        good = [f for f in fits if f.ok]
        if good:
            tol = _height_tol(part_top, z_tip)
            grad = occupancy_gradient(hm, z_tip, tol)
            pads = dict(occupied_thr=z_tip + tol, pad_width_m=gripper.finger_width_m)
            held = [f for f in good if antipodal(hm, f, grad, **pads)]
            if held:
                return _narrowest(held, hm.res), True
            first = _narrowest(good, hm.res)
            across = fit_jaws(hm, first.centre_xy, z_tip, first.angle_deg + 90.0, gripper, part_top)
            if across.width_m > 0 and float(np.linalg.norm(across.centre_xy - first.centre_xy)) > hm.res:
                moved = [fit_jaws(hm, across.centre_xy, z_tip, -90.0 + 180.0 * k / angles, gripper, part_top, region_top) for k in range(angles)]
                held = [f for f in moved if f.ok and antipodal(hm, f, grad, **pads)]
                if held:
                    return _narrowest(held, hm.res), True
            return first, False
        measured = [f for f in fits if f.width_m > 0]
        first_fail = first_fail or (min(measured, key=lambda f: f.width_m) if measured else fits[0])
    assert first_fail is not None
    raise SafetyRefusal(f"no grasp that can close on the part: at its narrowest it is {first_fail.width_m * 100:.1f} cm wide ({first_fail.why}); "
                        f"the gripper's stroke is {gripper.stroke_m * 100:.1f} cm")


GRASP_CANDIDATES = 8  # other points of the region tried when the best point has no antipodal grasp
GRASP_CANDIDATE_SPACING_M = 0.01  # at least this far apart
GRASP_CANDIDATE_ANGLES = 18  # jaw directions per candidate (10 deg apart: well inside the 25 deg friction cone)


def candidate_points(hm: HeightMap, rc: RegionCells, first_xy, k: int = GRASP_CANDIDATES, spacing: float = GRASP_CANDIDATE_SPACING_M) -> list[np.ndarray]:
    """Up to k points of the region's footprint besides `first_xy`: its cells ordered by affordance
    (then by depth inside the footprint), each kept only when at least `spacing` from the points
    already kept, so they spread over the region instead of crowding at its peak."""
    fp = cv2.morphologyEx(rc.any.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    dt = cv2.distanceTransform(np.pad(fp, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    rr, cc = np.nonzero(fp)
    order = np.lexsort((-dt[rr, cc], -rc.score[rr, cc]))
    kept = [np.asarray(first_xy, np.float64)]
    out = []
    for i in order:
        xy = hm.xy(float(rr[i]), float(cc[i]))
        if all(float(np.linalg.norm(xy - q)) >= spacing for q in kept):
            kept.append(xy)
            out.append(xy)
            if len(out) >= k:
                break
    return out


def local_top(hm: HeightMap, rc: RegionCells, xy) -> float:
    """The part's local top at `xy`: the median height of the region's top cells within 1 cm (3 cm
    when another part covers it), else the map's height there (best_point's rule)."""
    r, c = (int(round(v)) for v in hm.cell(xy))
    rr, cc = np.nonzero(rc.top)
    if rr.size:
        dist = np.hypot(rr - r, cc - c) * hm.res
        for radius in (0.01, 0.02, 0.03):
            near = dist <= radius
            if near.sum() >= 3:
                return float(np.median(hm.height[rr[near], cc[near]]))
    n = hm.height.shape[0]
    return float(hm.height[min(max(r, 0), n - 1), min(max(c, 0), n - 1)])


GRASP_CLEARANCE_WANTED_M = 0.01  # pads closer than this to a surface that is not the part: other points are tried


def pad_clearance(hm: HeightMap, fit: JawFit, part: np.ndarray, gripper, cap: float = 0.03) -> float:
    """How far (metres, up to `cap`) the two pads, over what they sweep from the opening to the part
    and where they land, stay from any surface that is not the part and stands above the fingertips.
    A pad that passes 2 mm from a teapot's body beside its handle touches the body where the body
    bulges out of the camera's sight; calibration errors of a few millimetres do the same."""
    obstacle = (hm.height > fit.z_tip + noise_tol(hm, 0.002)) & ~part  # 2 mm: the table's own noise is no obstacle
    if not obstacle.any():
        return cap
    dist = cv2.distanceTransform((~obstacle).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * hm.res
    a = math.radians(fit.angle_deg)
    d = np.array([math.cos(a), math.sin(a)])
    n = np.array([-d[1], d[0]])
    step = hm.res / 2
    half_w = gripper.finger_width_m / 2
    along = np.arange(fit.width_m / 2 + step / 2, fit.opening_m / 2 + gripper.finger_thickness_m + step / 2, step)
    A, C = np.meshgrid(along, np.arange(-half_w, half_w + step / 2, step))
    best = cap
    for side in (-1.0, 1.0):
        pts = fit.centre_xy[None, :] + side * A.reshape(-1, 1) * d[None, :] + C.reshape(-1, 1) * n[None, :]
        j = np.clip(np.floor((pts[:, 0] - hm.x0) / hm.res).astype(int), 0, dist.shape[1] - 1)
        i = np.clip(np.floor((pts[:, 1] - hm.y0) / hm.res).astype(int), 0, dist.shape[0] - 1)
        best = min(best, float(dist[i, j].min()))
    return best


def plan_region_grasp(hm: HeightMap, rc: RegionCells, gripper, *, z_offset: float) -> tuple[JawFit, np.ndarray, float]:
    """(fit, point, local top): plan_map_grasp at the region's best point; when that has no
    antipodal grasp (it would squeeze the part out, or none closes at all), or its pads pass within
    GRASP_CLEARANCE_WANTED_M of a surface that is not the part (`pad_clearance`), the same at up to
    GRASP_CANDIDATES other points of the region (`candidate_points`): the first antipodal one in
    their order with that clearance, else the antipodal one with the most. Only when none is
    antipodal, the best point's own answer (its narrowest fit, or its refusal)."""
    point, top = best_point(hm, rc)
    part = cv2.dilate(rc.any.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # a pixel of the part's edge may fall one cell out
    try:
        fit, held = _grasp_at(hm, point, top, gripper, z_offset=z_offset, region_top=rc.top, angles=36)
        refusal = None
    except SafetyRefusal as e:
        fit, held, refusal = None, False, e
    best = None  # (clearance, fit, point, top) of the roomiest antipodal grasp so far
    if held:
        clear = pad_clearance(hm, fit, part, gripper)
        if clear >= GRASP_CLEARANCE_WANTED_M:
            return fit, point, top
        best = (clear, fit, point, top)
    for q in candidate_points(hm, rc, point):
        q_top = local_top(hm, rc, q)
        try:
            f, ok = _grasp_at(hm, q, q_top, gripper, z_offset=z_offset, region_top=rc.top, angles=GRASP_CANDIDATE_ANGLES)
        except SafetyRefusal:
            continue
        if not ok:
            continue
        clear = pad_clearance(hm, f, part, gripper)
        if clear >= GRASP_CLEARANCE_WANTED_M:
            return f, q, q_top
        if best is None or clear > best[0] + hm.res / 2:
            best = (clear, f, q, q_top)
    if best is not None:
        return best[1], best[2], best[3]
    if refusal is not None:
        raise refusal
    return fit, point, top


def grasp_3d_map(
    aff: np.ndarray,
    region: np.ndarray,
    peak: tuple[int, int],
    depth_m: np.ndarray,
    K: Intrinsics,
    T_base_camera: np.ndarray,
    gripper,
    *,
    radius: int,
    max_depth: float,
    min_valid: int,
    z_offset: float,
) -> dict:
    """A top-down grasp from the affordance map (the `map` rule; see best_point and plan_map_grasp)."""
    u, v = peak
    p, d, nvalid = supported_point(depth_m, K, T_base_camera, peak, "grasp point", radius=radius, max_depth=max_depth, min_valid=min_valid)
    pts, flat = base_points(depth_m, K, T_base_camera, max_depth, around=(p, HEIGHT_MAP_HALF_M))
    hm = height_map(pts, p[:2])
    in_region = np.asarray(region, bool).reshape(-1)[flat]
    rc = region_cells(hm, pts, in_region, np.asarray(aff, np.float64).reshape(-1)[flat])
    fit, point, top = plan_region_grasp(hm, rc, gripper, z_offset=z_offset)
    return {
        "primitive": "grasp",
        "frame": "base",
        "units": "m",
        "rule": "map",
        "position": [float(fit.centre_xy[0]), float(fit.centre_xy[1]), float(fit.z_tip)],
        "angle_deg": fit.angle_deg,
        "surface_height": top,
        "width_m": float(fit.width_m),
        "opening_m": float(fit.opening_m),
        "finger_landing_top_m": [round(float(x), 4) for x in fit.finger_top_m],
        "best_point": [float(point[0]), float(point[1])],
        "ground_height_m": round(hm.ground, 4),
        "height_map_noise_m": round(hm.noise, 5),
        "pixel": [int(u), int(v)],
        "depth": d,
        "valid_depth_pixels": nvalid,
    }


# --- the push the robot executes: approach, contact and the straight line ---------------------------

PUSH_HEIGHT_M = 0.005  # the push runs this far above the table (under most overhangs, over nothing)
PUSH_CLEARANCE_M = 0.015  # the approach is this far behind the object's edge seen in depth
PUSH_OBJECT_MIN_M = 0.01  # a surface this far above the table is an object


PUSH_OFFSETS_M = (0.0, 0.01, -0.01, 0.02, -0.02, 0.03, -0.03, 0.04, -0.04)  # the line through the centre first, then parallel lines
PUSH_NEAR_OFFSET_M = 0.02  # lines this close to the centre are always tried ...
PUSH_OFFSET_HALF_WIDTH_FRAC = 0.5  # ... farther ones only within this fraction of the object's half-width across the push
PUSH_APPROACH_SEARCH_M = 0.04  # how far beyond the back edge a clear spot for the fingers is looked for


PUSH_HEIGHT_STEP_M = 0.015  # neighbouring cells whose heights differ more belong to different objects
PUSH_CONTACT_DEPTH_M = 0.015  # the push height is set by the object this far ahead of the contact


def _blob(hm: HeightMap, xy, min_h: float) -> np.ndarray | None:
    """The object at `xy`: the cells reached from it through seen cells higher than ground + min_h,
    each step changing height by less than PUSH_HEIGHT_STEP_M (a bottle beside a bowl stays apart,
    a mug's handle stays with its body). The nearest such cell within 1.5 cm seeds it when the
    point itself is low (a blade). None when nothing is there."""
    occ = hm.known & (hm.height > hm.ground + min_h)
    r, c = (int(round(x)) for x in hm.cell(xy))
    n = occ.shape[0]
    if not (0 <= r < n and 0 <= c < n):
        return None
    if not occ[r, c]:
        rr, cc = np.nonzero(occ)
        if rr.size == 0:
            return None
        k = int(np.argmin((rr - r) ** 2 + (cc - c) ** 2))
        if math.hypot(rr[k] - r, cc[k] - c) * hm.res > 0.015:
            return None
        r, c = int(rr[k]), int(cc[k])
    img = np.where(occ, hm.height, -10.0).astype(np.float32)
    mask = np.zeros((n + 2, n + 2), np.uint8)
    flags = 8 | (255 << 8) | cv2.FLOODFILL_MASK_ONLY
    cv2.floodFill(img, mask, (c, r), 0, PUSH_HEIGHT_STEP_M, PUSH_HEIGHT_STEP_M, flags)
    return mask[1:-1, 1:-1] > 0


def _object_min_h(hm: HeightMap, point_xy) -> float:
    """How high above the table a surface is an object: a flat one (scissors 6 mm, a blade 3 mm) above half its height."""
    h_pt = float(hm.sample(np.asarray(point_xy, np.float64)[None, :])[0]) - hm.ground
    return min(PUSH_OBJECT_MIN_M, max(noise_tol(hm, 0.0015), 0.5 * h_pt))


def _palm_top(hm: HeightMap, centre: np.ndarray, d: np.ndarray, gripper) -> float:
    """The highest surface under the palm at `centre` (the jaw axis across the push): it spans the
    fingers' full travel across, a finger's width along, as in fit_jaws."""
    n = np.array([-d[1], d[0]])
    step = hm.res / 2
    half_a, half_b = gripper.stroke_m / 2 + gripper.finger_thickness_m, gripper.finger_width_m / 2
    A, B = np.meshgrid(np.arange(-half_a, half_a + step / 2, step), np.arange(-half_b, half_b + step / 2, step))
    return float(hm.sample(centre[None, :] + A.reshape(-1, 1) * n[None, :] + B.reshape(-1, 1) * d[None, :]).max())


def _footprint_top(hm: HeightMap, centre: np.ndarray, d: np.ndarray, gripper) -> float:
    """The highest surface under the closed fingers at `centre`, the jaw axis across the push."""
    n = np.array([-d[1], d[0]])
    step = hm.res / 2
    half_a, half_b = gripper.finger_thickness_m, gripper.finger_width_m / 2
    A, B = np.meshgrid(np.arange(-half_a, half_a + step / 2, step), np.arange(-half_b, half_b + step / 2, step))
    foot = centre[None, :] + A.reshape(-1, 1) * n[None, :] + B.reshape(-1, 1) * d[None, :]
    return float(hm.sample(foot).max())


# A real camera loses the outermost pixels of every depth edge (its holes and flying pixels, which
# deploy/depth.py removes: 1-3 px, 1.5-4.5 mm at 0.8 m) and its hand-eye calibration is known to a
# few millimetres (docs/EVAL.md "Sensing"), so an object's back edge on a noisy map may lie this much
# farther back than seen: the push's approach keeps the extra distance. Exact depth: none.
PUSH_EDGE_MARGIN_M = 0.005
NOISY_MAP_M = 0.0002  # a map whose table noise exceeds this (RMS) came from a real camera


def edge_margin(hm: HeightMap) -> float:
    return PUSH_EDGE_MARGIN_M if hm.noise > NOISY_MAP_M else 0.0


# An object that runs off the +-16 cm map around the affordance point (a 30 cm ladle or spatula
# pushed by its head) is mapped again +-24 cm around its middle: cut off, the volume centroid (the
# push line) fell 2-5 cm toward the head, and the fingers could be planned onto the unseen handle
# (the map holds only the table off its edge).
PUSH_MAP_HALF_M = 0.24
PUSH_PALM_CLEARANCE_M = 0.005  # the palm passes at least this far above what is under it at the approach
PUSH_VIEW_MARGIN_PX = 4  # an approach or contact projecting closer than this to the image border is not seen


def plan_push(hm: HeightMap, point_xy, direction_xy, gripper, *, length_m: float, in_view=None) -> dict:
    """The straight push through the object's estimated centre, starting behind its back edge.

    The object is the connected region of the height map (higher than the table by
    PUSH_OBJECT_MIN_M) at the affordance point, its centre that region's centroid; the line runs
    through it along the instructed direction. Walking back along the line, the last cell of the
    object is the back edge (the contact); the approach is the first spot at least
    PUSH_CLEARANCE_M behind it where the closed fingers can descend without landing on anything.
    When a neighbour is there, parallel lines 1 and 2 cm to either side are tried (the contact
    still on the object), and on a wide object lines up to 4 cm aside, within half its half-width
    across the push; when none is clear the push is refused.

    `in_view(xy) -> bool` (push_3d_planned: inside the camera's image): a contact or an approach
    the camera does not see is not planned on. Beyond the image border the map holds no object and
    no neighbour (unseen cells are filled as the table), so the fingers could descend onto an
    unseen part of the object or onto a neighbour.
    """
    d = np.asarray(direction_xy, np.float64)
    d = d / max(float(np.linalg.norm(d)), 1e-12)
    nrm = np.array([-d[1], d[0]])
    min_h = _object_min_h(hm, point_xy)
    blob = _blob(hm, point_xy, min_h)
    if blob is None:
        c = np.asarray(point_xy, np.float64)
        blob = np.zeros(hm.height.shape, bool)
    else:
        rr, cc = np.nonzero(blob)
        # The centre of mass, as far as a top view tells: the centroid of the volume under the
        # seen surface (each cell weighted by its height), not of the footprint. A push line that
        # misses it spins the object: a spatula's 4 mm head has more area than its 1.2 cm handle
        # but a third of its volume, and pushed through the footprint's centroid it turned away.
        wgt = np.maximum(hm.height[rr, cc] - hm.ground, 0.0) + 1e-6
        c = hm.xy(float((rr * wgt).sum() / wgt.sum()), float((cc * wgt).sum() / wgt.sum()))
    obj_h = float(hm.height[blob].max()) - hm.ground if blob.any() else PUSH_OBJECT_MIN_M
    step = hm.res / 2
    ts = np.arange(0.0, hm.height.shape[0] * hm.res / 2 - 0.01, step)
    why = "no contact with the object on any line"
    found = bool(blob.any())
    # A line farther from the centre than PUSH_NEAR_OFFSET_M is tried only on a wide object, within
    # half its half-width: there the contact's normal is within 30 deg of the push on a round object
    # (sin 30 = 0.5), so the fingers still drive it forward (with some spin) rather than glance off.
    half_w = 0.0
    if found:
        rr, cc = np.nonzero(blob)
        across = (np.stack(hm.xy(rr, cc), 1) - c) @ nrm
        half_w = (float(across.max()) - float(across.min()) + hm.res) / 2
    offsets = [o for o in PUSH_OFFSETS_M if abs(o) <= PUSH_NEAR_OFFSET_M + 1e-9 or abs(o) <= PUSH_OFFSET_HALF_WIDTH_FRAC * half_w + 1e-9]
    for off in offsets if found else (0.0,):
        c_line = c + nrm * off
        on = _cells_at(hm, blob, c_line[None, :] - ts[:, None] * d[None, :])
        if found and not on.any():
            continue
        # Nothing stands out of the table at the point (a flat object, or no depth relief): the
        # contact is the affordance point itself.
        back = float(ts[np.flatnonzero(on).max()]) + step / 2 if found else 0.0
        contact = c_line - d * back
        # Below half the height of what the fingers meet first (the object within
        # PUSH_CONTACT_DEPTH_M ahead of the contact), so they meet it rather than pass over it: a
        # knife pushed at its 3 mm blade is pushed 2 mm high, not at half its 1.6 cm handle.
        ahead = contact[None, :] + np.arange(0.0, PUSH_CONTACT_DEPTH_M + step / 2, step)[:, None] * d[None, :]
        hit = _cells_at(hm, blob, ahead) if found else np.zeros(len(ahead), bool)
        local_h = float(hm.sample(ahead[hit]).max()) - hm.ground if hit.any() else obj_h
        z = hm.ground + min(PUSH_HEIGHT_M, max(0.002, 0.5 * local_h))
        if in_view is not None and not in_view(contact - d * step):
            why = "the object's back edge is outside the camera's view"
            continue
        approach, unseen = None, False
        clearance = PUSH_CLEARANCE_M + edge_margin(hm)
        for t in np.arange(clearance, clearance + PUSH_APPROACH_SEARCH_M, step):
            cand = contact - d * t
            if in_view is not None and not in_view(cand):
                unseen = True
                break
            top = _footprint_top(hm, cand, d, gripper)
            # The palm comes down finger_length above the fingertips and spans the stroke: a tall
            # neighbour beside the approach (a 10 cm bottle 4 cm aside) stops it there, and the
            # push line, shifted to the touch, runs over the object ("moved only 0.0 cm").
            palm = _palm_top(hm, cand, d, gripper)
            if top <= hm.ground + min_h and palm < z + gripper.finger_length_m - PUSH_PALM_CLEARANCE_M:
                approach = cand
                break
            if top <= hm.ground + min_h:
                top = palm
        if approach is None:
            why = ("the approach behind the object is outside the camera's view" if unseen else
                   f"a surface {100 * (top - hm.ground):.1f} cm above the table behind the object, where the closed fingers or the palm would descend")
            continue
        # The object travels the same distance however far back the fingers had to descend:
        # length_m is the push from the usual approach, PUSH_CLEARANCE_M behind the contact, so an
        # approach found farther back (beside a neighbour, behind a long tool's diagonal edge)
        # lengthens the line by the extra distance. Otherwise an approach 4-5 cm back left the
        # object 8 cm of push, and a long tool that turns while pushed moved less than 6 cm.
        end = contact + d * (length_m - PUSH_CLEARANCE_M)
        return {
            "approach": [float(approach[0]), float(approach[1]), float(z)],
            "contact": [float(contact[0]), float(contact[1]), float(z)],
            "object_centre": [float(c[0]), float(c[1])],
            "line_offset_m": off,
            "object_found": found,
            "end": [float(end[0]), float(end[1]), float(z)],
            "length_m": float(np.linalg.norm(end - approach)),
            "direction": [float(d[0]), float(d[1]), 0.0],
            "edge_behind_centre_m": round(back, 4),
            "ground_height_m": round(hm.ground, 4),
            "height_map_noise_m": round(hm.noise, 5),
        }
    raise SafetyRefusal(f"the push's approach is blocked: {why} (lines through the centre at ({c[0]:.3f}, {c[1]:.3f}) and up to {100 * max(abs(o) for o in offsets):.0f} cm beside it)")


PUSH_TURNS_DEG = (10.0, -10.0, 20.0, -20.0)  # when every line is blocked: the push turned by these, nearest first


def plan_push_turning(hm: HeightMap, point_xy, direction_xy, gripper, *, length_m: float, in_view=None, turns=PUSH_TURNS_DEG) -> dict:
    """plan_push along the instructed direction; when its approach is blocked on every line, the
    same turned by PUSH_TURNS_DEG (the object then moves along the turned line, still within the
    30 deg an instruction like "push it left" allows, with 10 deg to spare for the object's own
    drift). The plan records the turn (`turned_deg`); the first refusal is raised when none is clear."""
    d = np.asarray(direction_xy, np.float64)[:2]
    try:
        return {**plan_push(hm, point_xy, d, gripper, length_m=length_m, in_view=in_view), "turned_deg": 0.0}
    except SafetyRefusal as e:
        first = e
    for t in turns:
        a = math.radians(t)
        rot = np.array([d[0] * math.cos(a) - d[1] * math.sin(a), d[0] * math.sin(a) + d[1] * math.cos(a)])
        try:
            return {**plan_push(hm, point_xy, rot, gripper, length_m=length_m, in_view=in_view), "turned_deg": float(t)}
        except SafetyRefusal:
            continue
    raise SafetyRefusal(f"{first} (also turned by {', '.join(f'{t:+.0f}' for t in turns)} deg)")


def push_3d_planned(
    start: tuple[int, int],
    end_hint: tuple[float, float],
    depth_m: np.ndarray,
    K: Intrinsics,
    T_base_camera: np.ndarray,
    gripper,
    *,
    radius: int,
    max_depth: float,
    min_valid: int,
    length_m: float,
    end_is_place: bool = False,
) -> dict:
    """The push as the robot executes it: `push_3d`'s direction from the affordance point, then
    `plan_push_turning` (approach behind the object, contact, the line through its centre)."""
    base = push_3d(start, end_hint, depth_m, K, T_base_camera, radius=radius, max_depth=max_depth, min_valid=min_valid, z_offset=0.0, length_m=length_m,
                   end_is_place=end_is_place)
    p = np.asarray(base["start"], np.float64)
    pts, _ = base_points(depth_m, K, T_base_camera, max_depth, around=(p, HEIGHT_MAP_HALF_M))
    hm = height_map(pts, p[:2])
    min_h = _object_min_h(hm, p[:2])
    for _ in range(3):
        blob = _blob(hm, p[:2], min_h)
        if blob is None or not (blob[0].any() or blob[-1].any() or blob[:, 0].any() or blob[:, -1].any()):
            break
        # The object runs off the map (a hammer pushed by its head): a larger map, centred on the
        # middle of what is seen of it, until the whole object is on it.
        rr, cc = np.nonzero(blob)
        mid = hm.xy((rr.min() + rr.max()) / 2, (cc.min() + cc.max()) / 2)
        pts, _ = base_points(depth_m, K, T_base_camera, max_depth, around=(np.r_[mid, p[2]], PUSH_MAP_HALF_M))
        hm = height_map(pts, mid, half=PUSH_MAP_HALF_M)
    h, w = np.asarray(depth_m).shape
    size = hm.height.shape[0] * hm.res

    def in_view(xy) -> bool:
        # Off the map is unseen too: the map holds only the table there.
        if not (hm.x0 + 0.01 <= float(xy[0]) <= hm.x0 + size - 0.01 and hm.y0 + 0.01 <= float(xy[1]) <= hm.y0 + size - 0.01):
            return False
        uv = project(K, T_base_camera, [float(xy[0]), float(xy[1]), hm.ground])
        m = PUSH_VIEW_MARGIN_PX
        return bool(m <= uv[0] < w - m and m <= uv[1] < h - m)

    plan = plan_push_turning(hm, p[:2], base["direction"][:2], gripper, length_m=length_m, in_view=in_view)
    return {
        **base,
        "start": plan["approach"],
        "end": plan["end"],
        "length": plan["length_m"],
        "direction": plan["direction"],
        "approach": plan["approach"],
        "contact": plan["contact"],
        "affordance_point": [float(x) for x in p],
        "object_centre": plan["object_centre"],
        "edge_behind_centre_m": plan["edge_behind_centre_m"],
        "line_offset_m": plan["line_offset_m"],
        "turned_deg": plan["turned_deg"],
        "object_found": plan["object_found"],
        "ground_height_m": plan["ground_height_m"],
        "height_map_noise_m": plan["height_map_noise_m"],
    }
