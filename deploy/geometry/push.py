"""The push the robot executes: the approach behind the object, the contact and the straight line
through its volume centroid, turned when blocked, aimed in 3-D at a goal place."""

from __future__ import annotations

import math

import cv2
import numpy as np

from iga_jax.deploy.geometry.camera import DepthFrame, project
from iga_jax.deploy.geometry.heightmap import (
    HEIGHT_MAP_HALF_M,
    HeightMap,
    base_points,
    cells_at,
    height_map,
    noise_tol,
)
from iga_jax.deploy.geometry.records import push_3d
from iga_jax.errors import SafetyRefusal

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
        on = cells_at(hm, blob, c_line[None, :] - ts[:, None] * d[None, :])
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
        hit = cells_at(hm, blob, ahead) if found else np.zeros(len(ahead), bool)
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
    frame: DepthFrame,
    gripper,
    *,
    length_m: float,
    end_is_place: bool = False,
) -> dict:
    """The push as the robot executes it: `push_3d`'s direction from the affordance point, then
    `plan_push_turning` (approach behind the object, contact, the line through its centre)."""
    base = push_3d(start, end_hint, frame, z_offset=0.0, length_m=length_m, end_is_place=end_is_place)
    p = np.asarray(base["start"], np.float64)
    pts, _ = base_points(frame.depth_m, frame.K, frame.T_base_camera, frame.max_depth, around=(p, HEIGHT_MAP_HALF_M))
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
        pts, _ = base_points(frame.depth_m, frame.K, frame.T_base_camera, frame.max_depth, around=(np.r_[mid, p[2]], PUSH_MAP_HALF_M))
        hm = height_map(pts, mid, half=PUSH_MAP_HALF_M)
    h, w = np.asarray(frame.depth_m).shape
    size = hm.height.shape[0] * hm.res

    def in_view(xy) -> bool:
        # Off the map is unseen too: the map holds only the table there.
        if not (hm.x0 + 0.01 <= float(xy[0]) <= hm.x0 + size - 0.01 and hm.y0 + 0.01 <= float(xy[1]) <= hm.y0 + size - 0.01):
            return False
        uv = project(frame.K, frame.T_base_camera, [float(xy[0]), float(xy[1]), hm.ground])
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
