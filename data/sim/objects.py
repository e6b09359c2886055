"""Object models built from parts: each part is one URDF link with a name, so the segmentation
buffer's (object, link) pair gives exact part masks.

A model is a category plus fixed shape parameters (a mug with a C handle, a square mug, ...);
`build_urdf(model, scale, colours)` turns it into a URDF string. Every part is a link made of
primitives (box, cylinder, sphere) with its own `<inertial>` at the part's centroid (otherwise
pybullet puts the centre of mass at the link origin and pushes behave wrongly). The object frame
has z up and its lowest point at z = 0, so a model spawns resting on the table.

Only numpy here: the URDF text is plain strings, so the generator, the validator and the tests
can build models without a simulator.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

# Material density for masses (kg/m^3); ceramic and metal are heavier, but pushes only need
# plausible ratios between parts, and one density keeps each centre of mass at the geometric one.
DENSITY = 600.0
# Blades are steel plates modelled at their real size (3-4 mm thick), so they get steel's
# density: a pair of scissors weighs 80 g as real ones do (50-100 g), not 13 g. At 13 g the
# 40 N squeeze of the pads tipped the blade under a fingertip before the other pad met it.
STEEL_DENSITY = 7800.0
MIN_PART_MASS = 0.005
INTERIOR_RGBA = (0.12, 0.10, 0.09, 1.0)  # the dark disc that reads as a container's opening


@dataclasses.dataclass(frozen=True)
class Prim:
    """One primitive of a part, in the object frame (metres, radians)."""

    kind: str  # "box" | "cylinder" | "sphere"
    dims: tuple[float, ...]  # box: (x, y, z) full sizes; cylinder: (radius, length); sphere: (radius,)
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    collide: bool = True  # False: visual only (e.g. the dark interior of a mug)
    shade: float = 1.0  # multiplies the part colour (< 1 darkens), or -1 for INTERIOR_RGBA
    density: float = DENSITY  # kg/m^3 (STEEL_DENSITY for a blade)

    def scaled(self, s: float) -> Prim:
        return dataclasses.replace(self, dims=tuple(d * s for d in self.dims), xyz=tuple(v * s for v in self.xyz))

    def volume(self) -> float:
        if self.kind == "box":
            return float(np.prod(self.dims))
        if self.kind == "cylinder":
            return math.pi * self.dims[0] ** 2 * self.dims[1]
        return 4.0 / 3.0 * math.pi * self.dims[0] ** 3

    def points(self) -> np.ndarray:
        """Surface sample points in the object frame [n, 3] (box corners, cylinder rims, sphere caps)."""
        if self.kind == "box":
            hx, hy, hz = (d / 2 for d in self.dims)
            local = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        elif self.kind == "cylinder":
            r, h = self.dims
            a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
            ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
            local = np.concatenate([np.c_[ring, np.full(16, -h / 2)], np.c_[ring, np.full(16, h / 2)]])
        else:
            r = self.dims[0]
            local = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]])
        return local @ rpy_matrix(self.rpy).T + np.asarray(self.xyz)


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


Parts = list[tuple[str, list[Prim]]]

# ---------------------------------------------------------------- primitive helpers


def _box(sx, sy, sz, x=0.0, y=0.0, z=0.0, yaw=0.0, **kw) -> Prim:
    return Prim("box", (sx, sy, sz), (x, y, z), (0.0, 0.0, yaw), **kw)


def _cyl(r, h, x=0.0, y=0.0, z=0.0, rpy=(0.0, 0.0, 0.0), **kw) -> Prim:
    return Prim("cylinder", (r, h), (x, y, z), tuple(rpy), **kw)


def _interior(r, z) -> Prim:
    """A dark visual-only disc on a container's top face: it reads as the opening."""
    return _cyl(r, 0.002, z=z + 0.0005, collide=False, shade=-1)


def _c_handle(x0, z_lo, z_hi, reach, t=0.011, w=0.012, side=1.0, shape="C") -> list[Prim]:
    """A handle on the +x (side=1) or -x side of a body whose wall is at x0: two arms and an upright."""
    zc, hgt = (z_lo + z_hi) / 2, z_hi - z_lo
    xm = side * (x0 + reach / 2 - 0.002)
    arms = [_box(reach + 0.004, w, t, x=xm, z=z_hi - t / 2), _box(reach + 0.004, w, t, x=xm, z=z_lo + t / 2)]
    upright = _box(t, w, hgt, x=side * (x0 + reach - t / 2), z=zc)
    if shape == "D":  # a rounded outer edge: two short diagonal-ish blocks instead of square corners
        return arms + [upright, _box(t * 1.4, w, t * 1.4, x=side * (x0 + reach - t), z=z_hi - t), _box(t * 1.4, w, t * 1.4, x=side * (x0 + reach - t), z=z_lo + t)]
    return arms + [upright]


def _ring(r, z, t, h, n=12, shade=1.0) -> list[Prim]:
    """A ring of n wall boxes (a hollow rim) of radius r, wall thickness t, height h, centred at z."""
    chord = 2 * r * math.tan(math.pi / n) + 0.002
    return [_box(t, chord, h, x=r * math.cos(a), y=r * math.sin(a), z=z, yaw=a, shade=shade) for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]


# ---------------------------------------------------------------- builders (one per shape family)


def mug(r=0.04, h=0.095, reach=0.035, shape="C", square=False, handle_lo=0.2, handle_hi=0.85, handle_t=0.011, handle_w=0.012, **_) -> Parts:
    body = [_box(2 * r, 2 * r, h, z=h / 2) if square else _cyl(r, h, z=h / 2), _interior(r * 0.84 if not square else r * 0.8, h)]
    return [("body", body), ("handle", _c_handle(r, h * handle_lo, h * handle_hi, reach, t=handle_t, w=handle_w, shape=shape))]


def kettle(r=0.07, h=0.13, handle="top", spout_len=0.07, post_h=0.05, post_x=0.55, side_reach=0.04, spout_ang=0.8, spout_r=0.011,
           spout_z=0.35, **_) -> Parts:
    body = [_cyl(r, h, z=h / 2), _cyl(r * 0.25, 0.015, z=h + 0.0075, shade=0.7)]  # body + lid knob
    if handle == "top":  # an arch over the lid: two posts (at +-post_x * r) and a bar, along x
        hnd = [_box(0.012, 0.014, post_h, x=sx * r * post_x, z=h + post_h / 2) for sx in (-1, 1)] + [_box(2 * post_x * r + 0.012, 0.016, 0.014, z=h + post_h)]
    else:
        hnd = _c_handle(r, h * 0.25, h * 0.85, side_reach, t=0.014, w=0.016, side=-1.0)
    ang = spout_ang  # spout tilted up from horizontal, pointing +x
    L = spout_len
    cx, cz = r + 0.5 * L * math.cos(ang) - 0.01, h * spout_z + 0.5 * L * math.sin(ang)
    spout = [_cyl(spout_r, L, x=cx, z=cz, rpy=(0.0, math.pi / 2 - ang, 0.0))]
    return [("body", body), ("handle", hnd), ("spout", spout)]


def teapot(r=0.06, foot=0.02, spout_len=0.07, **_) -> Parts:
    body = [_cyl(r * 0.6, foot, z=foot / 2), Prim("sphere", (r,), (0.0, 0.0, foot + r * 0.85)), _cyl(r * 0.3, 0.02, z=foot + r * 1.85, shade=0.7)]
    zc = foot + r * 0.85
    hnd = _c_handle(r * 0.85, zc - r * 0.5, zc + r * 0.55, 0.04, t=0.013, w=0.014, side=-1.0)
    ang = 0.7
    spout = [_cyl(0.01, spout_len, x=r * 0.8 + 0.5 * spout_len * math.cos(ang), z=zc - r * 0.2 + 0.5 * spout_len * math.sin(ang), rpy=(0.0, math.pi / 2 - ang, 0.0))]
    return [("body", body), ("handle", hnd), ("spout", spout)]


def pan(r=0.11, h=0.035, handle_len=0.16, square=False, handle_w=0.022, handle_t=0.014, handle_z=0.75, **_) -> Parts:
    base = _box(2 * r, 2 * r, h, z=h / 2) if square else _cyl(r, h, z=h / 2)
    body = [base, _interior(r * 0.88, h)]
    hnd = [_box(handle_len, handle_w, handle_t, x=r + handle_len / 2 - 0.005, z=h * handle_z)]
    return [("pan", body), ("handle", hnd)]


def knife(blade_len=0.14, blade_w=0.024, handle_len=0.1, handle_t=0.016, handle_w=0.02, **_) -> Parts:
    blade = [_box(blade_len, blade_w, 0.003, x=blade_len / 2, z=0.0015, density=STEEL_DENSITY)]
    handle = [_box(handle_len, handle_w, handle_t, x=-handle_len / 2, z=handle_t / 2)]
    return [("handle", handle), ("blade", blade)]


def spatula(head_len=0.07, head_w=0.06, handle_len=0.18, round_handle=False, handle_w=0.02, **_) -> Parts:
    head = [_box(head_len, head_w, 0.004, x=head_len / 2, z=0.002)]
    if round_handle:
        handle = [_cyl(0.009, handle_len, x=-handle_len / 2, z=0.009, rpy=(0.0, math.pi / 2, 0.0))]
    else:
        handle = [_box(handle_len, handle_w, 0.012, x=-handle_len / 2, z=0.006)]
    return [("handle", handle), ("head", head)]


def ladle(head_r=0.04, head_h=0.03, handle_len=0.2, **_) -> Parts:
    head = [_cyl(head_r, head_h, x=head_r, z=head_h / 2), _interior(head_r * 0.82, head_h)]
    head[1] = dataclasses.replace(head[1], xyz=(head_r, 0.0, head[1].xyz[2]))
    handle = [_box(handle_len, 0.016, 0.01, x=-handle_len / 2 + 0.004, z=head_h - 0.005)]
    return [("handle", handle), ("head", head)]


def hammer(head_len=0.11, head_s=0.03, handle_len=0.24, handle_r=0.013, **_) -> Parts:
    head = [_box(head_s, head_len, head_s, x=handle_len / 2 + head_s / 2 - 0.005, z=head_s / 2)]
    handle = [_cyl(handle_r, handle_len, z=handle_r, rpy=(0.0, math.pi / 2, 0.0))]
    return [("handle", handle), ("head", head)]


def bottle(r=0.035, h=0.17, neck_r=0.015, neck_h=0.03, cap_h=0.022, square=False, **_) -> Parts:
    main = _box(2 * r, 2 * r, h, z=h / 2) if square else _cyl(r, h, z=h / 2)
    body = [main, _cyl(neck_r, neck_h, z=h + neck_h / 2)]
    cap = [_cyl(neck_r * 1.2, cap_h, z=h + neck_h + cap_h / 2)]
    return [("body", body), ("cap", cap)]


def scissors(blade_len=0.1, loop=0.035, blade_w=0.012, open_ang=0.12, **_) -> Parts:
    a = open_ang  # the half-angle between the blades (closed scissors: small)
    blades = [_box(blade_len, blade_w, 0.004, x=blade_len / 2 * math.cos(s * a), y=blade_len / 2 * math.sin(s * a), z=0.002, yaw=s * a, density=STEEL_DENSITY) for s in (-1, 1)]
    handles = []
    for s in (-1, 1):  # two square loops behind the pivot
        cy = s * (loop / 2 + 0.004)
        handles += [
            _box(loop, 0.007, 0.006, x=-loop / 2, y=cy + loop / 2 - 0.0035, z=0.003),
            _box(loop, 0.007, 0.006, x=-loop / 2, y=cy - loop / 2 + 0.0035, z=0.003),
            _box(0.007, loop, 0.006, x=-loop + 0.0035, y=cy, z=0.003),
            _box(0.007, loop, 0.006, x=-0.0035, y=cy, z=0.003),
        ]
    return [("handles", handles), ("blades", blades)]


def brush(bristle_len=0.06, bristle_w=0.05, bristle_h=0.03, handle_len=0.16, round_handle=False, **_) -> Parts:
    block = [_box(bristle_len, bristle_w, 0.012, x=bristle_len / 2, z=bristle_h + 0.006, shade=0.8)]
    bristles = [_box(bristle_len * 0.95, bristle_w * 0.92, bristle_h, x=bristle_len / 2, z=bristle_h / 2)]
    z = bristle_h + 0.006
    if round_handle:
        handle = [_cyl(0.011, handle_len, x=-handle_len / 2, z=z, rpy=(0.0, math.pi / 2, 0.0))] + block
    else:
        handle = [_box(handle_len, 0.022, 0.014, x=-handle_len / 2, z=z)] + block
    return [("handle", handle), ("bristles", bristles)]


LID_GRIP_HEIGHT_M = 0.022  # a lid's knob or bar stands this far above the lid: the 2 cm bite fits above the lid
LID_KNOB_RADIUS_M = 0.013
LID_BAR_WIDTH_M = 0.014


def box(w=0.12, d=0.09, h=0.07, lid_h=0.018, grip="knob", **_) -> Parts:
    """A box with a lid that overhangs it by 3 mm, and on the lid what real lids carry to be lifted
    by: a knob (grip="knob") or a bar along the lid's long side (grip="bar"). A plain lid 9-13 cm
    wide is wider than any common parallel gripper's stroke (85 mm) and offers no rim to pinch, so
    "open the box" would be a task no gripper could do; the knob or bar is pinched across it."""
    body = [_box(w, d, h, z=h / 2)]
    top = h + lid_h - 0.004
    lid = [_box(w + 0.006, d + 0.006, lid_h, z=top - lid_h / 2)]
    g = LID_GRIP_HEIGHT_M
    if grip == "bar":
        lid.append(_box(0.45 * w, LID_BAR_WIDTH_M, g, z=top + g / 2 - 0.001, shade=0.8))
    else:
        lid.append(_cyl(LID_KNOB_RADIUS_M, g, z=top + g / 2 - 0.001, shade=0.8))
    return [("body", body), ("lid", lid)]


BOWL_FLOOR_TOP_M = 0.014  # a bowl's floor: a 1 cm foot and a 6 mm floor disc


def bowl(r=0.07, h=0.05, **_) -> Parts:
    """A hollow bowl: foot, floor, a wall up to the rim, the rim ring on top.

    The inside is empty down to the floor (BOWL_FLOOR_TOP_M), as in a real bowl: a finger can go
    in beside the wall to grasp across the rim. (It used to be a solid cylinder 4 mm below the rim.)
    """
    wall_lo, rim_lo = BOWL_FLOOR_TOP_M, h - 0.016
    body = [_cyl(r * 0.65, 0.01, z=0.005), _cyl(r * 0.92, 0.006, z=BOWL_FLOOR_TOP_M - 0.003),
            *_ring(r * 0.96, (wall_lo + rim_lo) / 2, 0.012, rim_lo - wall_lo + 0.002), _interior(r * 0.8, BOWL_FLOOR_TOP_M)]
    rim = _ring(r * 0.96, h - 0.008, 0.012, 0.016)
    return [("body", body), ("rim", rim)]


BUILDERS: dict[str, Callable[..., Parts]] = {
    "mug": mug, "cup": mug, "kettle": kettle, "teapot": teapot, "pan": pan, "knife": knife,
    "spatula": spatula, "ladle": ladle, "hammer": hammer, "bottle": bottle, "scissors": scissors,
    "brush": brush, "box": box, "bowl": bowl,
}


@dataclasses.dataclass(frozen=True)
class Model:
    name: str
    category: str
    params: dict
    unseen: bool = False  # held out: never in a training scene

    def parts(self, scale: float = 1.0) -> Parts:
        raw = BUILDERS[self.category](**self.params)
        return [(name, [p.scaled(scale) for p in prims]) for name, prims in raw]

    @property
    def part_names(self) -> list[str]:
        return [n for n, _ in self.parts()]


def _m(name, category, unseen=False, **params) -> Model:
    return Model(name, category, params, unseen)


# The model table. `unseen=True` models (and every model of the held-out categories teapot and
# ladle) form the unseen-object split: they appear only in test and evaluation scenes 4-6.
MODELS: dict[str, Model] = {
    m.name: m
    for m in [
        _m("mug_classic", "mug", r=0.04, h=0.095, reach=0.035),
        _m("mug_d_handle", "mug", r=0.042, h=0.09, reach=0.04, shape="D"),
        _m("mug_tall", "mug", r=0.036, h=0.12, reach=0.03),
        _m("mug_square", "mug", unseen=True, r=0.038, h=0.1, reach=0.035, square=True),
        _m("cup_small", "cup", r=0.033, h=0.065, reach=0.025),
        _m("cup_wide", "cup", r=0.045, h=0.06, reach=0.028, shape="D"),
        _m("cup_espresso", "cup", unseen=True, r=0.027, h=0.05, reach=0.022),
        _m("kettle_top", "kettle", r=0.07, h=0.13, handle="top"),
        _m("kettle_side", "kettle", r=0.065, h=0.15, handle="side", spout_len=0.06),
        _m("kettle_squat", "kettle", unseen=True, r=0.08, h=0.1, handle="top", spout_len=0.08),
        _m("teapot_round", "teapot", unseen=True, r=0.06),
        _m("teapot_small", "teapot", unseen=True, r=0.048, foot=0.015, spout_len=0.055),
        _m("pan_frying", "pan", r=0.11, h=0.035, handle_len=0.16),
        _m("pan_sauce", "pan", r=0.08, h=0.06, handle_len=0.14),
        _m("pan_griddle", "pan", unseen=True, r=0.1, h=0.025, handle_len=0.15, square=True),
        _m("knife_chef", "knife", blade_len=0.15, blade_w=0.03, handle_len=0.1),
        _m("knife_paring", "knife", blade_len=0.09, blade_w=0.018, handle_len=0.08, handle_t=0.014),
        _m("knife_cleaver", "knife", unseen=True, blade_len=0.13, blade_w=0.06, handle_len=0.1, handle_t=0.018),
        _m("spatula_flat", "spatula", head_len=0.07, head_w=0.06, handle_len=0.18),
        _m("spatula_wide", "spatula", head_len=0.09, head_w=0.08, handle_len=0.16, round_handle=True),
        _m("spatula_slim", "spatula", unseen=True, head_len=0.08, head_w=0.035, handle_len=0.2),
        _m("ladle_soup", "ladle", unseen=True, head_r=0.04, handle_len=0.2),
        _m("ladle_small", "ladle", unseen=True, head_r=0.03, head_h=0.022, handle_len=0.15),
        _m("hammer_claw", "hammer", head_len=0.11, handle_len=0.24),
        _m("hammer_mallet", "hammer", head_len=0.09, head_s=0.045, handle_len=0.2, handle_r=0.014),
        _m("hammer_small", "hammer", unseen=True, head_len=0.08, head_s=0.024, handle_len=0.18, handle_r=0.01),
        _m("bottle_water", "bottle", r=0.035, h=0.17),
        _m("bottle_square", "bottle", r=0.032, h=0.15, square=True),
        _m("bottle_squat", "bottle", unseen=True, r=0.045, h=0.11, neck_r=0.02, neck_h=0.02),
        _m("scissors_office", "scissors", blade_len=0.1, loop=0.035),
        _m("scissors_kitchen", "scissors", unseen=True, blade_len=0.12, loop=0.042),
        _m("brush_scrub", "brush", bristle_len=0.06, bristle_w=0.05, handle_len=0.15),
        _m("brush_paint", "brush", unseen=True, bristle_len=0.04, bristle_w=0.03, bristle_h=0.025, handle_len=0.18, round_handle=True),
        _m("box_shoe", "box", w=0.14, d=0.09, h=0.06, grip="bar"),
        _m("box_cube", "box", w=0.09, d=0.09, h=0.08),
        _m("box_flat", "box", unseen=True, w=0.16, d=0.11, h=0.04, lid_h=0.014),
        _m("bowl_deep", "bowl", r=0.07, h=0.055),
        _m("bowl_shallow", "bowl", unseen=True, r=0.085, h=0.04),
    ]
}

CATEGORIES = sorted({m.category for m in MODELS.values()})


def models(unseen: bool | None = None, category: str | None = None) -> list[Model]:
    """Models in table order; unseen=False gives the training set, True the held-out one."""
    return [m for m in MODELS.values() if (unseen is None or m.unseen == unseen) and (category is None or m.category == category)]


# ---------------------------------------------------------------- procedural variation (--shapes varied)

SHAPES = ("fixed", "varied")
# Appended to the scene generator's seed-sequence key for the shape generator: a stream of its own,
# so varying the shapes consumes nothing of the scene's (categories, base models, colours, camera,
# poses are drawn as with "fixed"; only the models' proportions differ).
SHAPES_KEY = 0x5A9E
# A continuous parameter is drawn from the span of the category's training models' values,
# widened by this fraction each way: real instances of a category spread wider than 2-3 sets.
SPAN_WIDEN = 0.15
# Parameters the table's models leave at the builder's default (handle position and thickness,
# spout angle, ...) get a range of their own: (low, high), absolute. Each range holds the default.
DETAIL_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "mug": {"handle_lo": (0.12, 0.3), "handle_hi": (0.75, 0.9), "handle_t": (0.009, 0.014), "handle_w": (0.010, 0.016)},
    "cup": {"handle_lo": (0.12, 0.3), "handle_hi": (0.75, 0.9), "handle_t": (0.009, 0.013), "handle_w": (0.010, 0.015)},
    "kettle": {"post_h": (0.04, 0.065), "post_x": (0.45, 0.65), "side_reach": (0.035, 0.05), "spout_ang": (0.6, 1.0),
               "spout_r": (0.009, 0.014), "spout_z": (0.25, 0.45)},
    "pan": {"handle_w": (0.018, 0.028), "handle_t": (0.011, 0.017), "handle_z": (0.6, 0.85)},
    "knife": {"handle_w": (0.016, 0.024)},
    "spatula": {"handle_w": (0.016, 0.024)},
    "scissors": {"blade_w": (0.010, 0.015), "open_ang": (0.08, 0.2)},
}
# Hard limits on a drawn value where the widened span would break the model: a bottle wider than
# 7.2 cm no longer fits the default gripper (85 mm stroke, 4 mm a side) across its body.
PARAM_CAPS: dict[str, dict[str, tuple[float, float]]] = {"bottle": {"r": (0.0, 0.036)}}
# A varied training model stays at least this far from every held-out model of its category: the
# largest relative (log) difference over the table's parameters, after the best common scale
# within the scene's scale jitter (`shape_distance`). Of the fixed training models, cup_small (6.7%)
# and hammer_claw (7.7%) are the nearest to a held-out one. scissors_office is scissors_kitchen
# scaled by 1/1.2, inside the jitter, so their distance is 0: only a varied pair of scissors differs in shape.
HELD_OUT_MARGIN = 0.06
MAX_DRAWS = 64  # rejection sampling: tries before a variant is given up for the base model itself


def _builder_defaults(category: str) -> dict:
    import inspect

    sig = inspect.signature(BUILDERS[category])
    return {k: v.default for k, v in sig.parameters.items() if v.default is not inspect.Parameter.empty}


def full_params(model: Model) -> dict:
    """Every builder parameter of `model`, its table values over the builder's defaults."""
    return {**_builder_defaults(model.category), **model.params}


def table_params(category: str) -> list[str]:
    """The continuous parameters any table model of `category` sets: the ones that define a model."""
    return sorted({k for m in models(category=category) for k, v in m.params.items() if isinstance(v, float)})


def shape_distance(a: dict, b: dict, keys: Sequence[str], scale_jitter: float) -> float:
    """How far two parameter sets of one category are apart as shapes: inf if a discrete choice
    (handle kind, square body, ...) differs; else the largest |log a_k - log b_k - s| over `keys`,
    for the best common log-scale s the scene's scale jitter could apply to one against the other."""
    for k in set(a) | set(b):
        if not isinstance(a.get(k), float) and a.get(k) != b.get(k):
            return math.inf
    d = np.array([math.log(a[k] / b[k]) for k in keys])
    if d.size == 0:
        return 0.0
    lim = math.log((1 + scale_jitter) / (1 - scale_jitter))
    s = float(np.clip((d.max() + d.min()) / 2, -lim, lim))
    return float(np.abs(d - s).max())


def variation_ranges(category: str) -> dict[str, tuple[float, float]]:
    """(low, high) of every continuous parameter a varied model of `category` draws."""
    seen = [full_params(m) for m in models(unseen=False, category=category)]
    if not seen:
        raise ValueError(f"{category}: a held-out category has no training models to vary")
    out = {}
    for k, v in seen[0].items():
        if isinstance(v, float):
            vals = [p[k] for p in seen]
            out[k] = (min(vals) / (1 + SPAN_WIDEN), max(vals) * (1 + SPAN_WIDEN))
    out.update(DETAIL_RANGES.get(category, {}))
    for k, (lo, hi) in PARAM_CAPS.get(category, {}).items():
        out[k] = (max(out[k][0], lo), min(out[k][1], hi))
    return out


def shape_rng(rng: np.random.Generator) -> np.random.Generator:
    """The shape generator of a scene drawn from `rng`: a child of rng's seed sequence under
    SHAPES_KEY, read without advancing or spawning from `rng` (as the appearance generator)."""
    ss = getattr(rng.bit_generator, "seed_seq", None)
    if not isinstance(ss, np.random.SeedSequence):
        raise ValueError("shapes 'varied' needs a generator made from a seed (np.random.default_rng(seed))")
    return np.random.default_rng(np.random.SeedSequence(ss.entropy, spawn_key=(*ss.spawn_key, SHAPES_KEY)))


def vary(model: Model, srng: np.random.Generator, scale_jitter: float) -> Model:
    """A new training model of `model`'s category: each continuous parameter drawn uniformly from
    `variation_ranges`, each discrete one (handle kind, square, ...) from the values the category's
    training models use, redrawn while it lies within HELD_OUT_MARGIN of a held-out model
    (`shape_distance`). The name stays the base model's (the split and the reports key on it);
    the parameters travel in the scene spec. A held-out model is never varied."""
    if model.unseen:
        raise ValueError(f"{model.name}: held-out models are never varied")
    seen = [full_params(m) for m in models(unseen=False, category=model.category)]
    held = [full_params(m) for m in models(unseen=True, category=model.category)]
    keys = table_params(model.category)
    ranges = variation_ranges(model.category)
    base = full_params(model)
    for _ in range(MAX_DRAWS):
        params = {}
        for k, v in base.items():
            if isinstance(v, float):
                lo, hi = ranges[k]
                params[k] = round(float(srng.uniform(lo, hi)), 5)
            else:
                options = sorted({p[k] for p in seen}, key=repr)
                params[k] = options[int(srng.integers(len(options)))]
        if all(shape_distance(params, h, keys, scale_jitter) >= HELD_OUT_MARGIN for h in held):
            return dataclasses.replace(model, params=params)
    return model


def body_model(b: dict) -> Model:
    """The model of a spec body: the table's, or its varied parameters (`vary`) where it has them."""
    m = MODELS[b["model"]]
    return dataclasses.replace(m, params=b["params"]) if "params" in b else m


# ---------------------------------------------------------------- URDF


def _rgba(colour: Sequence[float], shade: float) -> tuple[float, float, float, float]:
    if shade < 0:
        return INTERIOR_RGBA
    return (min(1.0, colour[0] * shade), min(1.0, colour[1] * shade), min(1.0, colour[2] * shade), 1.0)


def _geometry(p: Prim) -> str:
    if p.kind == "box":
        return f'<box size="{p.dims[0]:.6g} {p.dims[1]:.6g} {p.dims[2]:.6g}"/>'
    if p.kind == "cylinder":
        return f'<cylinder radius="{p.dims[0]:.6g}" length="{p.dims[1]:.6g}"/>'
    return f'<sphere radius="{p.dims[0]:.6g}"/>'


def _origin(p: Prim) -> str:
    return f'<origin xyz="{p.xyz[0]:.6g} {p.xyz[1]:.6g} {p.xyz[2]:.6g}" rpy="{p.rpy[0]:.6g} {p.rpy[1]:.6g} {p.rpy[2]:.6g}"/>'


def _inertial(prims: list[Prim]) -> str:
    solid = [p for p in prims if p.collide]
    masses = np.array([p.volume() * p.density for p in solid])
    mass = max(MIN_PART_MASS, float(masses.sum()))
    com = (np.array([p.xyz for p in solid]) * masses[:, None]).sum(0) / masses.sum()
    pts = np.concatenate([p.points() for p in solid])
    ext = np.maximum(pts.max(0) - pts.min(0), 1e-3)  # inertia of the part's bounding box: plausible, cheap
    ixx, iyy, izz = (mass / 12 * (ext[1] ** 2 + ext[2] ** 2), mass / 12 * (ext[0] ** 2 + ext[2] ** 2), mass / 12 * (ext[0] ** 2 + ext[1] ** 2))
    return (
        f'<inertial><origin xyz="{com[0]:.6g} {com[1]:.6g} {com[2]:.6g}"/><mass value="{mass:.6g}"/>'
        f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/></inertial>'
    )


def lift(parts: Parts) -> Parts:
    """Shift every primitive so the object's lowest point is at z = 0."""
    zmin = min(float(p.points()[:, 2].min()) for _, prims in parts for p in prims if p.collide)
    return [(n, [dataclasses.replace(p, xyz=(p.xyz[0], p.xyz[1], p.xyz[2] - zmin)) for p in prims]) for n, prims in parts]


def build_urdf(name: str, parts: Parts, colours: dict[str, Sequence[float]]) -> str:
    """A URDF whose links are the parts (first part = base link), joined by fixed joints."""
    out = [f'<?xml version="1.0"?>\n<robot name="{name}">']
    for i, (pname, prims) in enumerate(parts):
        if len(prims) > 16:  # pybullet keeps at most 16 shapes per compound link
            raise ValueError(f"{name}: part {pname} has {len(prims)} primitives (at most 16)")
        out.append(f'  <link name="{pname}">\n    {_inertial(prims)}')
        for j, p in enumerate(prims):
            r, g, b, a = _rgba(colours[pname], p.shade)
            out.append(
                f'    <visual>{_origin(p)}<geometry>{_geometry(p)}</geometry>'
                f'<material name="{pname}_{j}"><color rgba="{r:.4f} {g:.4f} {b:.4f} {a:.4f}"/></material></visual>'
            )
            if p.collide:
                out.append(f"    <collision>{_origin(p)}<geometry>{_geometry(p)}</geometry></collision>")
        out.append("  </link>")
        if i:
            out.append(
                f'  <joint name="{parts[0][0]}_to_{pname}" type="fixed"><parent link="{parts[0][0]}"/>'
                f'<child link="{pname}"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>'
            )
    out.append("</robot>\n")
    return "\n".join(out)


def box_urdf(name: str, size: Sequence[float], rgba: Sequence[float], mass: float, com_z: float | None = None) -> str:
    """A single-link box (table, cube distractors), centred at its origin."""
    sx, sy, sz = size
    col = f'<origin xyz="0 0 0"/><geometry><box size="{sx:.6g} {sy:.6g} {sz:.6g}"/></geometry>'
    i = mass / 12
    return (
        f'<?xml version="1.0"?>\n<robot name="{name}"><link name="body">'
        f'<inertial><origin xyz="0 0 {0.0 if com_z is None else com_z:.6g}"/><mass value="{mass:.6g}"/>'
        f'<inertia ixx="{i * (sy * sy + sz * sz):.6g}" ixy="0" ixz="0" iyy="{i * (sx * sx + sz * sz):.6g}" iyz="0" izz="{i * (sx * sx + sy * sy):.6g}"/></inertial>'
        f'<visual>{col}<material name="m"><color rgba="{rgba[0]:.4f} {rgba[1]:.4f} {rgba[2]:.4f} 1"/></material></visual>'
        f"<collision>{col}</collision></link></robot>\n"
    )


def part_points(parts: Parts) -> dict[str, np.ndarray]:
    """Per part, surface sample points in the object frame (for principal axes and extents)."""
    return {n: np.concatenate([p.points() for p in prims if p.collide] or [p.points() for p in prims]) for n, prims in parts}
