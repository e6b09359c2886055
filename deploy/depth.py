"""Depth pre-processing on the robot side: a real depth camera's frame -> the depth the geometry plans on.

    clean = clean_depth(depth_m)          # [H, W] float32 metres, 0 = no reading
    clean.depth, clean.noise_coeff        # the cleaned frame; RMS noise = noise_coeff * z^2

An active-stereo camera (a RealSense D4xx) returns per-pixel noise that grows with the square of
the distance, "flying pixels" between the two sides of a depth edge, and holes. The controller's
height map (deploy/geometry/) takes the highest point of each 2.5 mm cell, so a single flying
pixel becomes a post in mid-air beside an object, and the cell maximum of a few noisy pixels sits
about one noise RMS above the surface. The steps, in the order the RealSense post-processing
pipeline runs its own (its spatial and hole-filling filters; the temporal one needs several frames
and the controller acts on one):

  noise estimate   the stereo law's coefficient c (RMS = c z^2) from the frame itself: the robust
                   spread (MAD) of a Laplacian that cancels planes and ramps (Immerkaer 1996), divided
                   by z^2. A noise-free frame gives 0, a 1 mm depth unit alone about 0.3 mm.
  flying pixels    a reading is kept when at least FLYING_MIN_SUPPORT of its 8 neighbours lie within
                   the tolerance of its depth (FLYING_TOL_M plus FLYING_TOL_SIGMAS noise RMS of the
                   difference): a pixel on a surface has neighbours on it, a pixel between two
                   surfaces has none (FLYING_PASSES passes).
  small holes      a missing reading with at least HOLE_MIN_NEIGHBOURS valid neighbours that agree
                   with one another takes their median: a dropped pixel on a surface, never the gap
                   at an edge (there the neighbours disagree).
  spatial filter   an edge-preserving mean over a (2 SPATIAL_RADIUS_PX + 1)^2 window: the neighbours
                   within SPATIAL_DELTA_SIGMAS noise RMS of the pixel (the RealSense spatial filter's
                   "delta" is the same idea). Only on a noisy frame: under NOISE_FLOOR the frame is
                   left as it is, so an exact depth (a simulator's z-buffer) is planned on unchanged.

numpy + OpenCV only (deploy/ takes no training stack).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

# Below this noise (RMS metres at 1 m) the frame is treated as exact and not smoothed: a 1 mm
# depth unit's rounding alone is 0.29 mm RMS (0.45 mm at 1 m for a table at 0.8 m), which smoothing
# cannot meaningfully improve and no landing check notices; the D435 is 3.6 mm at 1 m.
NOISE_FLOOR = 0.001
FLYING_TOL_M = 0.004  # neighbours on one surface: adjacent pixels of a 45-deg-tilted table at 0.8 m differ ~2 mm
FLYING_TOL_SIGMAS = 3.0  # ... plus this many RMS of the difference of two noisy readings (sqrt 2 sigma)
# A reading on a surface keeps 5 of its 8 neighbours on that surface beside a straight edge (the
# other 3 are the edge's own holes and flying pixels), 3-4 at a corner; a flying pixel agrees with
# at most the one or two flying pixels beside it. Two passes: a flying pixel that leaned on another
# loses it. (Measured on a 5 cm step under the D435 model: readings more than 2 cm off the true
# surface, 171 raw, 60 after one pass at 2, 2 after two passes at 4.)
FLYING_MIN_SUPPORT = 4
FLYING_PASSES = 2
HOLE_MIN_NEIGHBOURS = 5  # of 8: a hole surrounded by one surface, not the gap at an edge
SPATIAL_RADIUS_PX = 2  # 5x5: the interior noise drops ~5x
SPATIAL_DELTA_SIGMAS = 3.0  # neighbours farther than this many RMS of the difference are another surface
NOISE_MIN_PIXELS = 200  # fewer usable pixels than this: no estimate (0, the frame left as it is)

_LAPLACE = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)  # sum of squares 36: std 6 sigma on white noise


@dataclasses.dataclass(frozen=True)
class CleanDepth:
    depth: np.ndarray  # [H, W] float32 metres, 0 = no reading
    noise_coeff: float  # estimated RMS noise = noise_coeff * z^2 (metres; z in metres)
    flying: int  # readings removed as flying pixels
    filled: int  # holes filled from their neighbours
    smoothed: bool  # whether the spatial filter ran

    def sigma(self, z):
        """Estimated RMS depth noise (m) at depth z (m)."""
        return self.noise_coeff * np.square(z)


def _valid(d: np.ndarray, max_depth: float) -> np.ndarray:
    return np.isfinite(d) & (d > 0) & (d <= max_depth)


def _shifts(r: int):
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if (dy, dx) != (0, 0)]


def _shifted(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """a shifted so that out[y, x] = a[y + dy, x + dx] (fill outside)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
    xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
    out[yd, xd] = a[ys, xs]
    return out


def estimate_noise(depth_m: np.ndarray, max_depth: float = 2.0) -> float:
    """The stereo-law coefficient c (RMS = c z^2) of a frame's noise; 0 for an exact frame.

    Immerkaer's Laplacian cancels any plane or ramp; its median absolute value over pixels whose
    3x3 window is all valid, divided by z^2, is robust to the edges (a minority of pixels)."""
    d = np.asarray(depth_m, np.float32)
    ok = _valid(d, max_depth)
    if ok.sum() < NOISE_MIN_PIXELS:
        return 0.0
    lap = cv2.filter2D(np.where(ok, d, 0).astype(np.float32), -1, _LAPLACE, borderType=cv2.BORDER_REPLICATE)
    full = cv2.erode(ok.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    if full.sum() < NOISE_MIN_PIXELS:
        return 0.0
    r = np.abs(lap[full]) / np.square(d[full])
    return float(1.4826 * np.median(r) / 6.0)


def reject_flying(depth_m: np.ndarray, coeff: float, max_depth: float) -> tuple[np.ndarray, int]:
    """(depth with the flying pixels set to 0, how many): see the module docstring."""
    d = np.asarray(depth_m, np.float32)
    ok = _valid(d, max_depth)
    tol = (FLYING_TOL_M + FLYING_TOL_SIGMAS * np.sqrt(2.0) * coeff * np.square(d)).astype(np.float32)
    support = np.zeros(d.shape, np.int32)
    for dy, dx in _shifts(1):
        nb = _shifted(d, dy, dx, 0.0)
        support += (_valid(nb, max_depth) & (np.abs(nb - d) <= tol)).astype(np.int32)
    fly = ok & (support < FLYING_MIN_SUPPORT)
    return np.where(fly, 0.0, np.where(ok, d, 0.0)).astype(np.float32), int(fly.sum())


def fill_small_holes(depth_m: np.ndarray, coeff: float, max_depth: float) -> tuple[np.ndarray, int]:
    """(depth with 1-2 pixel holes inside one surface filled by their neighbours' median, how many)."""
    d = np.asarray(depth_m, np.float32)
    ok = _valid(d, max_depth)
    stack = np.stack([_shifted(np.where(ok, d, np.nan).astype(np.float32), dy, dx, np.nan) for dy, dx in _shifts(1)])
    n = np.isfinite(stack).sum(0)
    cand = ~ok & (n >= HOLE_MIN_NEIGHBOURS)
    if not cand.any():
        return np.where(ok, d, 0.0).astype(np.float32), 0
    sub = stack[:, cand]
    lo, hi, med = np.nanmin(sub, 0), np.nanmax(sub, 0), np.nanmedian(sub, 0)
    agree = (hi - lo) <= FLYING_TOL_M + FLYING_TOL_SIGMAS * np.sqrt(2.0) * coeff * np.square(med)
    out = np.where(ok, d, 0.0).astype(np.float32)
    ys, xs = np.nonzero(cand)
    out[ys[agree], xs[agree]] = med[agree]
    return out, int(agree.sum())


def spatial_filter(depth_m: np.ndarray, coeff: float, max_depth: float) -> np.ndarray:
    """The edge-preserving mean of the module docstring (missing readings stay missing)."""
    d = np.asarray(depth_m, np.float32)
    ok = _valid(d, max_depth)
    delta = (SPATIAL_DELTA_SIGMAS * np.sqrt(2.0) * coeff * np.square(d)).astype(np.float32)
    acc = np.where(ok, d, 0.0).astype(np.float32)
    cnt = ok.astype(np.float32)
    for dy, dx in _shifts(SPATIAL_RADIUS_PX):
        nb = _shifted(d, dy, dx, 0.0)
        use = ok & _valid(nb, max_depth) & (np.abs(nb - d) <= delta)
        acc += np.where(use, nb, 0.0)
        cnt += use
    return np.where(ok, acc / np.maximum(cnt, 1.0), 0.0).astype(np.float32)


def clean_depth(depth_m: np.ndarray, *, max_depth: float = 2.0, noise_coeff: float | None = None) -> CleanDepth:
    """The steps of the module docstring. `noise_coeff`: the camera's RMS coefficient (RMS = c z^2)
    when known (a datasheet's figure, CAM.json `depth_noise_coeff`); None estimates it from the frame."""
    d = np.asarray(depth_m, np.float32)
    coeff = estimate_noise(d, max_depth) if noise_coeff is None else float(noise_coeff)
    if coeff < NOISE_FLOOR:
        return CleanDepth(d, coeff, 0, 0, False)
    flying = 0
    for _ in range(FLYING_PASSES):
        d, n = reject_flying(d, coeff, max_depth)
        flying += n
    d, filled = fill_small_holes(d, coeff, max_depth)
    d = spatial_filter(d, coeff, max_depth)
    return CleanDepth(d, coeff, flying, filled, True)
