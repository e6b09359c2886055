"""The map-based grasp rule (`--grasp-rule map`): the part's local width on the height map, the
opening it needs, both fingers' landing spots clear, antipodal pad faces, other points of the part
when the best one has no grasp."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from iga_jax.deploy.geometry.camera import DepthFrame, supported_point
from iga_jax.deploy.geometry.heightmap import (
    HEIGHT_MAP_HALF_M,
    HeightMap,
    base_points,
    cells_at,
    height_map,
    noise_tol,
)
from iga_jax.errors import SafetyRefusal
from iga_jax.geometry import normalize_angle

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
        on = cells_at(hm, region_top, run)
        if part_top is not None and not (on[:k].any() and on[-k:].any()):
            # A map's region is never exactly the part: a blob narrower than a bowl's 1.2 cm wall or a
            # handle's bar leaves the edges the pads touch just outside it, on the same surface. So
            # within GRASP_REGION_REACH_M of the region a touch counts as on it where the surface is
            # no higher than the part's own top: never a cap standing over the shoulder it covers.
            # (Only when the region alone fails: the dilation is the only cost here.)
            near = cells_at(hm, _grown(region_top, hm.res), run) & (profile[i_lo : i_hi + 1] <= part_top + noise_tol(hm, GRASP_REGION_STEP_M))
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
    frame: DepthFrame,
    gripper,
    *,
    z_offset: float,
) -> dict:
    """A top-down grasp from the affordance map (the `map` rule; see best_point and plan_map_grasp)."""
    u, v = peak
    p, d, nvalid = supported_point(frame, peak, "grasp point")
    pts, flat = base_points(frame.depth_m, frame.K, frame.T_base_camera, frame.max_depth, around=(p, HEIGHT_MAP_HALF_M))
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
