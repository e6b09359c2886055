"""A top-down height map of the table from the depth: the metric view the map-based grasp rule
and the push planner use; the table's level and noise on it (table_level), and the height margins
that widen with that noise (noise_tol)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from iga_jax.camera import Intrinsics, deproject, project, to_camera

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
        if all(to_camera(T_base_camera, q)[2] > 1e-3 for q in corners):
            uv = np.array([project(K, T_base_camera, q) for q in corners])
            u0, v0 = (max(0, int(np.floor(x)) - 1) for x in uv.min(0))
            u1, v1 = min(w, int(np.ceil(uv[:, 0].max())) + 2), min(h, int(np.ceil(uv[:, 1].max())) + 2)
    crop = np.asarray(z[v0:v1, u0:u1], np.float32)
    ok = np.isfinite(crop) & (crop > 0) & (crop <= max_depth)
    vv, uu = np.nonzero(ok)
    zz = crop[vv, uu]
    uu, vv = uu + u0, vv + v0
    # In float32 (the intrinsics too): a frame's few hundred thousand points, at the controller's pace.
    K32 = dataclasses.replace(K, fx=np.float32(K.fx), fy=np.float32(K.fy), cx=np.float32(K.cx), cy=np.float32(K.cy))
    x, y, _ = deproject(K32, uu.astype(np.float32), vv.astype(np.float32), zz)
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


def cells_at(hm: HeightMap, mask: np.ndarray, xy: np.ndarray) -> np.ndarray:
    n = mask.shape[0]
    j = np.floor((xy[:, 0] - hm.x0) / hm.res).astype(int)
    i = np.floor((xy[:, 1] - hm.y0) / hm.res).astype(int)
    ok = (i >= 0) & (i < n) & (j >= 0) & (j < n)
    out = np.zeros(len(xy), bool)
    out[ok] = mask[i[ok], j[ok]]
    return out
