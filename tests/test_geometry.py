"""Action geometry against hand-derived values, and a hypothesis fuzz of the whole action builder."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iga_jax.deploy import geometry
from iga_jax.deploy.safety import SafetyConfig, check_action
from iga_jax.errors import SafetyRefusal
from iga_jax.gripper import Gripper


def rect_mask(theta_short_deg: float, short: float = 40, long: float = 120, size: int = 320) -> np.ndarray:
    """A filled rectangle whose short side points at `theta_short_deg` (counter-clockwise on screen)."""
    t = math.radians(theta_short_deg)
    s = np.array([math.cos(t), -math.sin(t)])  # image v grows downward
    lg = np.array([-s[1], s[0]])
    c = np.array([size / 2, size / 2])
    corners = [c + a * s * short / 2 + b * lg * long / 2 for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    m = np.zeros((size, size), np.uint8)
    cv2.fillPoly(m, [np.round(np.array(corners) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return m


def angle_diff(a: float, b: float) -> float:
    """Distance between two jaw-axis angles (mod 180)."""
    d = (a - b) % 180.0
    return min(d, 180.0 - d)


@pytest.mark.parametrize("theta", [-80, -60, -45, -30, -10, -1, 0, 1, 10, 30, 45, 60, 80, 89.6, -89.6, 90])
def test_short_side_angle_of_rotated_rectangles(theta):
    box = geometry.rotated_box(rect_mask(theta))
    assert -90.0 <= box.angle_deg < 90.0
    assert angle_diff(box.angle_deg, theta) <= 0.5
    assert box.short_len == pytest.approx(40, abs=2.0)
    assert box.long_len == pytest.approx(120, abs=2.0)


def test_normalize_angle_wraps_to_the_half_open_range():
    assert geometry.normalize_angle(90) == -90
    assert geometry.normalize_angle(-90) == -90
    assert geometry.normalize_angle(135) == pytest.approx(-45)
    assert geometry.normalize_angle(-100) == pytest.approx(80)
    assert geometry.normalize_angle(180) == 0


def test_deprojection_matches_hand_derived_point_within_1mm():
    K = geometry.Intrinsics(640, 480, fx=600.0, fy=610.0, cx=320.0, cy=240.0)
    # Camera 0.8 m above the base origin looking straight down: camera x = base x,
    # camera y = -base y, camera z = -base z.
    T = np.array([[1, 0, 0, 0.1], [0, -1, 0, -0.5], [0, 0, -1, 0.8], [0, 0, 0, 1]], float)
    u, v, z = 440.0, 180.0, 0.75
    p_cam = geometry.deproject(K, u, v, z)
    # By hand: x = (440-320)*0.75/600 = 0.15, y = (180-240)*0.75/610 = -0.0737705
    assert p_cam == pytest.approx([0.15, -0.07377049, 0.75], abs=1e-6)
    p_base = geometry.to_base(T, p_cam)
    expect = np.array([0.1 + 0.15, -0.5 + 0.07377049, 0.8 - 0.75])
    assert np.abs(p_base - expect).max() < 1e-3


def _flat_scene(h=0.05, cam_height=0.8):
    K = geometry.Intrinsics(320, 240, fx=300.0, fy=300.0, cx=160.0, cy=120.0)
    T = np.array([[1, 0, 0, 0.0], [0, -1, 0, 0.0], [0, 0, -1, cam_height], [0, 0, 0, 1]], float)
    depth = np.full((240, 320), cam_height - h, np.float32)
    return K, T, depth


def test_grasp_z_is_exactly_h_minus_2cm_and_angle_maps_to_base():
    K, T, depth = _flat_scene(h=0.05)
    depth[::7, ::5] = 0.0  # RealSense-like holes must not move the median
    box = geometry.rotated_box(rect_mask(30, size=240))
    a = geometry.grasp_3d(box, (120, 120), geometry.DepthFrame(depth, K, T, radius=5, max_depth=2.0, min_valid=15), z_offset=0.02)
    h = a["surface_height"]
    assert h == pytest.approx(0.05, abs=1e-6)
    assert a["position"][2] == h - 0.02
    # By hand: on-screen direction (cos30, -sin30) -> camera (cos30, -sin30, 0) -> base (cos30, sin30, 0),
    # i.e. +30 deg about base z for this downward-looking camera.
    assert angle_diff(a["angle_deg"], 30.0) < 0.5


def test_too_few_valid_depth_pixels_is_a_refusal():
    K, T, depth = _flat_scene()
    depth[100:140, 100:140] = 0.0
    box = geometry.rotated_box(rect_mask(0, size=240))
    with pytest.raises(SafetyRefusal, match="valid depth pixels"):
        geometry.grasp_3d(box, (120, 120), geometry.DepthFrame(depth, K, T, radius=5, max_depth=2.0, min_valid=15), z_offset=0.02)


def test_robust_depth_ignores_zeros_nan_and_far_readings():
    d = np.full((21, 21), 0.5, np.float32)
    d[::2] = 0.0
    d[1, :] = np.nan
    d[3, :] = 9.0
    med, n = geometry.robust_depth(d, 10, 10, 3, max_depth=2.0)
    assert med == pytest.approx(0.5)
    assert n == 4 * 7  # window rows 7..13: the odd ones (7, 9, 11, 13) are valid, 7 columns each


def test_push_2d_left_is_minus_u_unit_and_13cm_long():
    a = geometry.push_2d((100.0, 80.0), (40.0, 80.0), 0.13, pixels_per_metre=500.0)
    assert a["direction"] == pytest.approx([-1.0, 0.0])
    assert math.hypot(*a["direction"]) == pytest.approx(1.0)
    assert a["length"] == pytest.approx(0.13 * 500.0)
    assert a["end"] == pytest.approx([100.0 - 65.0, 80.0])


def test_push_3d_is_horizontal_unit_and_013m():
    K, T, depth = _flat_scene(h=0.04)
    a = geometry.push_3d((160, 120), (100.0, 140.0), geometry.DepthFrame(depth, K, T, radius=4, max_depth=2.0, min_valid=10), z_offset=0.02, length_m=0.13)
    d = np.asarray(a["direction"])
    assert np.linalg.norm(d) == pytest.approx(1.0)
    assert d[2] == 0.0
    assert np.linalg.norm(np.subtract(a["end"], a["start"])) == pytest.approx(0.13)
    # Image -u is base -x for this camera, image +v is base -y.
    assert d[0] < 0 and d[1] < 0
    assert a["start"][2] == pytest.approx(0.04 - 0.02)


def test_push_without_direction_is_refused():
    with pytest.raises(SafetyRefusal, match="no direction"):
        geometry.push_2d((10.0, 10.0), (10.0, 10.0), 0.13, 100.0)


# --- fuzz: whatever the inputs, an action is finite and inside its bounds, or it is refused -------------

_ws = SafetyConfig(workspace={"x": (-0.4, 0.4), "y": (-0.4, 0.4), "z": (-0.02, 0.3)}, min_valid_depth_pixels=10)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    theta=st.floats(-180, 180),
    short=st.floats(1, 60),
    long_=st.floats(1, 150),
    cu=st.floats(0, 160),
    cv=st.floats(0, 120),
    cam_h=st.floats(0.2, 1.5),
    tilt=st.floats(-0.6, 0.6),
    f=st.floats(60, 900),
    hole_frac=st.floats(0, 1),
    nan_frac=st.floats(0, 0.5),
    end=st.tuples(st.floats(-400, 600), st.floats(-400, 600)),
    push=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_fuzz_actions_are_finite_and_in_bounds(theta, short, long_, cu, cv, cam_h, tilt, f, hole_frac, nan_frac, end, push, seed):
    rng = np.random.default_rng(seed)
    w, h = 160, 120
    mask = np.zeros((h, w), np.uint8)
    t = math.radians(theta)
    rect = ((cu, cv), (short, long_), math.degrees(t))
    cv2.fillPoly(mask, [np.round(cv2.boxPoints(rect)).astype(np.int32)], 1)
    K = geometry.Intrinsics(w, h, fx=f, fy=f, cx=w / 2, cy=h / 2)
    c, s = math.cos(tilt), math.sin(tilt)
    R = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0, 0, cam_h]
    depth = (cam_h + rng.normal(0, 0.05, (h, w))).astype(np.float32)
    depth[rng.random((h, w)) < hole_frac] = 0.0
    depth[rng.random((h, w)) < nan_frac] = np.nan
    try:
        box = geometry.rotated_box(mask)
        ys, xs = np.nonzero(mask)
        peak = (int(xs[len(xs) // 2]), int(ys[len(ys) // 2]))
        frame = geometry.DepthFrame(depth, K, T, radius=3, max_depth=_ws.max_depth_m, min_valid=_ws.min_valid_depth_pixels)
        aff = mask.astype(np.float32)
        for three_d in (True, False, "map"):
            try:
                if push and three_d == "map":
                    a = geometry.push_3d_planned(peak, end, frame, Gripper(), length_m=0.13)
                elif push:
                    a = (geometry.push_3d(peak, end, frame, z_offset=0.02, length_m=0.13) if three_d
                         else geometry.push_2d(peak, end, 0.13, 400.0))
                elif three_d == "map":
                    a = geometry.grasp_3d_map(aff, mask.astype(bool), peak, frame, Gripper(), z_offset=0.02)
                else:
                    a = geometry.grasp_3d(box, peak, frame, z_offset=0.02) if three_d else geometry.grasp_2d(box, peak, 400.0)
            except SafetyRefusal:
                continue
            try:
                check_action(a, _ws, (w, h))
            except SafetyRefusal:
                continue
            values = [v for k in ("position", "start", "end", "direction", "approach", "contact") if k in a for v in a[k]]
            values += [a[k] for k in ("opening_m", "width_m") if k in a]
            if "opening_m" in a and a.get("rule") == "map":
                assert 0 < a["opening_m"] <= Gripper().stroke_m  # never a grasp that cannot close
            values += [a[k] for k in ("angle_deg", "length") if k in a]
            assert all(math.isfinite(v) for v in values)
            pts = [a["position"]] if a["primitive"] == "grasp" else [a["start"], a["end"]]
            for p in pts:
                if three_d:
                    assert all(_ws.workspace[ax][0] <= x <= _ws.workspace[ax][1] for ax, x in zip("xyz", p, strict=True))
                else:
                    assert 0 <= p[0] <= w - 1 and 0 <= p[1] <= h - 1
            if "angle_deg" in a:
                assert -90 <= a["angle_deg"] < 90
    except SafetyRefusal:
        pass


# --- the map rule (geometry.plan_map_grasp) on constructed height maps --------------------------

RES = geometry.HEIGHT_MAP_RES_M


def _hm(fill):
    """A 32 cm square height map centred on the origin; `fill(x, y) -> height` on cell centres."""
    n = int(round(2 * geometry.HEIGHT_MAP_HALF_M / RES))
    x0 = y0 = -geometry.HEIGHT_MAP_HALF_M
    c = (np.arange(n) + 0.5) * RES
    X, Y = np.meshgrid(x0 + c, y0 + c)
    h = np.asarray(fill(X, Y), np.float64)
    return geometry.HeightMap(x0, y0, RES, h, np.ones_like(h, bool), 0.0)


def test_map_rule_ring_rim_jaws_radial_across_the_wall():
    # A hollow ring (a rim): outer radius 6 cm, wall 1.2 cm, 5 cm tall, empty inside.
    hm = _hm(lambda X, Y: np.where((np.hypot(X, Y) <= 0.06) & (np.hypot(X, Y) >= 0.048), 0.05, 0.0))
    fit = geometry.plan_map_grasp(hm, (0.054, 0.0), 0.05, Gripper(), z_offset=0.02)
    # By hand: at (5.4 cm, 0) the wall's local width is radial (the x axis), 1.2 cm; the opening is
    # 1.2 + 2 x 1 cm margin = 3.2 cm; one finger lands inside the ring, one outside; z = 5 - 2 = 3 cm.
    assert abs(fit.angle_deg) <= 5.0
    assert fit.width_m == pytest.approx(0.012, abs=RES)
    assert fit.opening_m == pytest.approx(fit.width_m + 0.02, abs=1e-9)
    assert fit.z_tip == pytest.approx(0.03)
    assert fit.centre_xy == pytest.approx([0.054, 0.0], abs=RES)
    # The paper's rule would take the whole ring's box: 12 cm, wider than the 8.5 cm stroke.
    across = geometry.fit_jaws(hm, (0.0, 0.054), 0.03, 90.0, Gripper())
    assert across.ok  # the same wall reached from another side is the same 1.2 cm
    assert not geometry.fit_jaws(hm, (0.054, 0.0), 0.03, 90.0, Gripper()).ok  # tangent: a long chord, not the wall


def test_map_rule_thin_handle_beside_tall_body():
    # A 6 x 6 cm body 10 cm tall at the origin; a handle bar 1.2 cm wide, 8 cm high, from x = 3 to 6.5 cm.
    def fill(X, Y):
        body = (np.abs(X) <= 0.03) & (np.abs(Y) <= 0.03)
        handle = (X > 0.03) & (X <= 0.065) & (np.abs(Y) <= 0.006)
        return np.where(body, 0.10, np.where(handle, 0.08, 0.0))

    hm = _hm(fill)
    fit = geometry.plan_map_grasp(hm, (0.0475, 0.0), 0.08, Gripper(), z_offset=0.02)
    # By hand: across the bar (the y axis, -90 deg), 1.2 cm wide, opening 3.2 cm, z = 8 - 2 = 6 cm; the
    # fingers (y = +-1.6 .. 2.8 cm, x = 3.75 .. 5.75 cm) land on the table, clear of the body (x <= 3 cm).
    assert fit.angle_deg == pytest.approx(-90.0, abs=5.0)
    assert fit.width_m == pytest.approx(0.012, abs=RES)
    assert fit.opening_m == pytest.approx(0.032, abs=RES)
    assert fit.z_tip == pytest.approx(0.06)
    assert max(fit.finger_top_m) == 0.0
    # Along the bar the run reaches through the body (taller than the fingertips): 9.5 cm, more than the
    # stroke (the measure stops where no gripper could reach, past 8 cm).
    along = geometry.fit_jaws(hm, (0.0475, 0.0), 0.06, 0.0, Gripper())
    assert not along.ok and "stroke" in along.why and along.width_m > 0.08


def test_map_rule_finger_on_a_taller_neighbour_is_avoided():
    # A 2 cm wide bar 4 cm high along x, and a 12 cm tall box 1 cm beside it on +y.
    def fill(X, Y):
        bar = (np.abs(Y) <= 0.01) & (np.abs(X) <= 0.06)
        wall = (Y >= 0.02) & (Y <= 0.05) & (np.abs(X) <= 0.1)
        return np.where(bar, 0.04, np.where(wall, 0.12, 0.0))

    hm = _hm(fill)
    across = geometry.fit_jaws(hm, (0.0, 0.0), 0.02, 90.0, Gripper())
    # By hand: opening 2 + 2 x 1 cm = 4 cm puts the +y finger at y = 2 .. 3.2 cm, on the 12 cm box; the
    # 0.7 and 0.4 cm margins put it at 1.7 / 1.4 cm .. +1.2 cm: still on the box. So across is refused...
    assert not across.ok and max(across.finger_top_m) == pytest.approx(0.12)
    # ... and the rule takes the one direction left, along the bar (12 cm > stroke), or refuses.
    with pytest.raises(SafetyRefusal, match="stroke"):
        geometry.plan_map_grasp(hm, (0.0, 0.0), 0.04, Gripper(), z_offset=0.02)


def test_map_rule_part_wider_than_the_stroke_is_refused_with_the_reason():
    # A 10 x 10 cm box 5 cm high (a lid): narrowest 10 cm, the stroke 8.5 cm.
    hm = _hm(lambda X, Y: np.where((np.abs(X) <= 0.05) & (np.abs(Y) <= 0.05), 0.05, 0.0))
    with pytest.raises(SafetyRefusal, match=r"10\.\d cm wide.*8\.5 cm"):
        geometry.plan_map_grasp(hm, (0.0, 0.0), 0.05, Gripper(), z_offset=0.02)
    # A wider gripper closes on it: 10 cm + 2 cm margins <= 14 cm.
    fit = geometry.plan_map_grasp(hm, (0.0, 0.0), 0.05, Gripper(stroke_m=0.14), z_offset=0.02)
    assert fit.width_m == pytest.approx(0.10, abs=RES) and fit.opening_m == pytest.approx(0.12, abs=RES)


@pytest.mark.parametrize("tilt", [30.0, -50.0])
def test_map_rule_tilted_bar_jaws_across_its_width(tilt):
    # A bar 2 cm wide, 12 cm long, 3 cm high, its long axis at `tilt` deg about z.
    t = math.radians(tilt)
    along = lambda X, Y: X * math.cos(t) + Y * math.sin(t)  # noqa: E731
    across = lambda X, Y: -X * math.sin(t) + Y * math.cos(t)  # noqa: E731
    hm = _hm(lambda X, Y: np.where((np.abs(along(X, Y)) <= 0.06) & (np.abs(across(X, Y)) <= 0.01), 0.03, 0.0))
    fit = geometry.plan_map_grasp(hm, (0.0, 0.0), 0.03, Gripper(), z_offset=0.02)
    # By hand: the jaw axis is the bar's normal, tilt + 90 deg (normalised), the width 2 cm (a grid
    # sampled at 2.5 mm widens a tilted edge by up to a cell), z = 3 - 2 = 1 cm.
    want = geometry.normalize_angle(tilt + 90.0)
    assert abs(geometry.normalize_angle(fit.angle_deg - want)) <= 5.0
    assert fit.width_m == pytest.approx(0.02, abs=1.5 * RES)
    assert fit.z_tip == pytest.approx(0.01)


def test_map_rule_flat_part_fingertips_down_to_the_table():
    # A flat plate 4 mm high (a scissors blade), 2.4 cm wide along y, 8 cm long along x, on a table
    # 1 cm above the map's zero (the measured ground).
    hm = _hm(lambda X, Y: np.where((np.abs(X) <= 0.04) & (np.abs(Y) <= 0.012), 0.014, 0.01))
    hm = dataclasses.replace(hm, ground=0.01)
    fit = geometry.plan_map_grasp(hm, (0.0, 0.0), 0.014, Gripper(), z_offset=0.02)
    # By hand: 4 mm - 2 cm is below the table, so the fingertips go to the lowest the rule allows,
    # 0.5 mm above the table (1.05 cm), covering 3.5 of the plate's 4 mm; jaws across its 2.4 cm.
    assert fit.z_tip == pytest.approx(0.0105)
    assert abs(abs(fit.angle_deg) - 90.0) <= 5.0
    assert fit.width_m == pytest.approx(0.024, abs=RES)
    # Never into the table for a sheet: a 1 mm plate rises 0.5 mm above the fingertips, not more
    # than the 0.5 mm tolerance (half of what is above them): nothing to close on, refused.
    sheet = dataclasses.replace(_hm(lambda X, Y: np.where((np.abs(X) <= 0.04) & (np.abs(Y) <= 0.012), 0.011, 0.01)), ground=0.01)
    with pytest.raises(SafetyRefusal, match="no grasp"):
        geometry.plan_map_grasp(sheet, (0.0, 0.0), 0.011, Gripper(), z_offset=0.02)


def test_push_plan_starts_behind_the_object_through_its_centre():
    # A 6 cm cylinder 8 cm high at (5, 2) cm; push along +x from a point off its centre.
    hm = _hm(lambda X, Y: np.where(np.hypot(X - 0.05, Y - 0.02) <= 0.03, 0.08, 0.0))
    plan = geometry.plan_push(hm, (0.06, 0.03), (1.0, 0.0), Gripper(), length_m=0.13)
    # By hand: the line runs through the centre (y = 2 cm); the back edge is at x = 2 cm; the
    # approach 1.5 cm behind it, at x = 0.5 cm; the end 13 cm further; 5 mm above the table.
    assert plan["object_centre"] == pytest.approx([0.05, 0.02], abs=RES)
    assert plan["contact"][:2] == pytest.approx([0.02, 0.02], abs=RES)
    assert plan["approach"] == pytest.approx([0.005, 0.02, 0.005], abs=RES)
    assert np.subtract(plan["end"], plan["approach"]) == pytest.approx([0.13, 0.0, 0.0], abs=1e-9)


def test_push_with_a_blocked_approach_is_refused():
    # The same cylinder with a 10 cm tall box filling the space behind it (x in [-6, 1.9] cm).
    def fill(X, Y):
        cyl = np.hypot(X - 0.05, Y - 0.02) <= 0.03
        wall = (X >= -0.06) & (X <= 0.019) & (np.abs(Y - 0.02) <= 0.08)
        return np.where(cyl, 0.08, np.where(wall, 0.10, 0.0))

    with pytest.raises(SafetyRefusal, match="blocked"):
        geometry.plan_push(_hm(fill), (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13)


def test_map_rule_round_part_grasped_through_its_centre_not_on_a_chord():
    # A 7 cm cylinder (a bottle's body) 15 cm tall at the origin; the map's best point 2.375 cm
    # off its axis (a cell centre). There the narrowest width is the chord across the radius:
    # 2 sqrt(3.5^2 - 2.375^2) = 5.14 cm, whose ends' normals are asin(2.375 / 3.5) = 43 deg off the
    # jaw axis, outside the pads' 25 deg friction cone: the squeeze would push the bottle out.
    # The rule takes the narrowest antipodal chord through the point instead: its normals 25 deg off
    # at most, so its distance from the axis is at most 3.5 sin 25 = 1.48 cm and its width at least
    # 2 sqrt(3.5^2 - 1.48^2) = 6.34 cm (the diameter, 7 cm, at most).
    hm = _hm(lambda X, Y: np.where(np.hypot(X, Y) <= 0.035, 0.15, 0.0))
    grad = geometry.occupancy_gradient(hm, 0.13, 0.004)
    chord = geometry.fit_jaws(hm, (0.02375, 0.0), 0.13, 90.0, Gripper())
    assert chord.ok and chord.width_m == pytest.approx(2 * math.sqrt(0.035**2 - 0.02375**2), abs=1.5 * RES)
    assert not geometry.antipodal(hm, chord, grad)
    fit = geometry.plan_map_grasp(hm, (0.02375, 0.0), 0.15, Gripper(), z_offset=0.02)
    assert geometry.antipodal(hm, fit, grad)
    assert float(np.hypot(*fit.centre_xy)) <= 0.035 * math.sin(math.radians(25)) + RES
    assert 2 * math.sqrt(0.035**2 - (0.035 * math.sin(math.radians(25))) ** 2) - 1.5 * RES <= fit.width_m <= 0.07 + 1.5 * RES
    assert fit.z_tip == pytest.approx(0.13)


def test_antipodal_straight_walls_face_the_pads():
    # A 2 cm wide bar along x: across it (90 deg) the walls face the pads; at 45 deg they are 45 deg off.
    hm = _hm(lambda X, Y: np.where((np.abs(X) <= 0.06) & (np.abs(Y) <= 0.01), 0.03, 0.0))
    grad = geometry.occupancy_gradient(hm, 0.01, 0.004)
    assert geometry.antipodal(hm, geometry.fit_jaws(hm, (0.0, 0.0), 0.01, 90.0, Gripper()), grad)
    assert not geometry.antipodal(hm, geometry.fit_jaws(hm, (0.0, 0.0), 0.01, 45.0, Gripper()), grad)


def _blocked_centre_line(wide: bool):
    # A cylinder 8 cm high at (5, 2) cm, radius 7 cm (wide) or 3 cm; a 5 cm tall box behind it
    # (x <= 1.9 cm) covering y in [0.5, 3.5] cm, under the palm (6 cm above the fingertips). The closed fingers' footprint reaches 1.2 cm
    # (finger thickness) either side of the line: every line within 2 cm of the centre is blocked
    # (2 + 2 - 1.2 = 2.8 < 3.5), the lines 3 cm aside are clear (2 + 3 - 1.2 = 3.8 > 3.5).
    r = 0.07 if wide else 0.03

    def fill(X, Y):
        cyl = np.hypot(X - 0.05, Y - 0.02) <= r
        wall = (X >= -0.10) & (X <= 0.019) & (np.abs(Y - 0.02) <= 0.015)
        return np.where(wall, 0.05, np.where(cyl, 0.08, 0.0))

    return _hm(fill)


def test_push_wide_object_uses_a_line_up_to_half_its_half_width_aside():
    # By hand: the wide cylinder's half-width across the push is 7 cm, so lines up to 3.5 cm aside
    # are tried (3 cm; 4 cm is beyond): the first clear one is 3 cm aside, +3 cm tried first.
    hm = _blocked_centre_line(wide=True)
    plan = geometry.plan_push(hm, (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13)
    off = plan["line_offset_m"]
    assert off == pytest.approx(0.03)
    assert plan["contact"][1] == pytest.approx(0.02 + off, abs=1e-9)
    # The contact is the cylinder's back edge on that line: x = 5 - sqrt(7^2 - off^2) cm.
    assert plan["contact"][0] == pytest.approx(0.05 - math.sqrt(0.07**2 - off**2), abs=RES)
    assert plan["approach"][0] < plan["contact"][0] - 0.014
    # The narrow cylinder (half-width 3 cm -> at most 2 cm aside) stays refused.
    with pytest.raises(SafetyRefusal, match="blocked.*up to 2 cm"):
        geometry.plan_push(_blocked_centre_line(wide=False), (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13)


def test_push_not_planned_where_the_camera_does_not_see():
    # The 6 cm cylinder of the plan test, its back half beyond the image border (x < 4 cm unseen):
    # the map shows nothing there, but the object may be; the push is refused, not planned onto it.
    hm = _hm(lambda X, Y: np.where(np.hypot(X - 0.05, Y - 0.02) <= 0.03, 0.08, 0.0))
    plan = geometry.plan_push(hm, (0.06, 0.03), (1.0, 0.0), Gripper(), length_m=0.13, in_view=lambda xy: True)
    assert plan["contact"][:2] == pytest.approx([0.02, 0.02], abs=RES)
    with pytest.raises(SafetyRefusal, match="outside the camera's view"):
        geometry.plan_push(hm, (0.06, 0.03), (1.0, 0.0), Gripper(), length_m=0.13, in_view=lambda xy: xy[0] >= 0.04)
    # Only the approaches unseen (x < 1.3 cm): on the lines 0, 1 and 2 cm aside the back edge is at
    # x = 2, 2.17 and 2.76 cm (5 - sqrt(3^2 - off^2)), the approach 1.5 cm behind it: 0.5, 0.67 and
    # 1.26 cm, all unseen: refused too.
    with pytest.raises(SafetyRefusal, match="approach behind the object is outside"):
        geometry.plan_push(hm, (0.06, 0.03), (1.0, 0.0), Gripper(), length_m=0.13, in_view=lambda xy: xy[0] >= 0.013)


def test_map_rule_recentres_on_a_round_part_when_no_chord_through_the_point_holds():
    # The same 7 cm cylinder, but the instructed part is only its +x half (region_top: x >= -0.5 cm),
    # and the point is 2.375 cm off the axis on +x. Through the point, every line toward the axis
    # ends on the -x half (not the part: refused), so what closes are chords whose ends both lie on
    # x >= -0.5 cm, the narrowest the 5.14 cm one along y, 43 deg off antipodal. The point moves to the
    # midpoint of that chord's perpendicular run (the x axis, -3.5 .. 3.5 cm): the axis, where
    # the diameter along y (ends at (0, +-3.5) cm, on the part's edge) is antipodal: 7 cm.
    hm = _hm(lambda X, Y: np.where(np.hypot(X, Y) <= 0.035, 0.15, 0.0))
    n = hm.height.shape[0]
    X = hm.x0 + (np.arange(n) + 0.5) * RES
    region_top = (hm.height > 0) & (X[None, :] >= -0.005)
    fit = geometry.plan_map_grasp(hm, (0.02375, 0.0), 0.15, Gripper(), z_offset=0.02, region_top=region_top)
    assert fit.centre_xy == pytest.approx([0.0, 0.0], abs=1.5 * RES)
    assert fit.width_m == pytest.approx(0.07, abs=1.5 * RES)
    assert abs(fit.angle_deg) == pytest.approx(90.0, abs=5.0)


def test_push_height_from_what_the_fingers_meet_first():
    # A knife: a 3 mm blade (x in [2, 10] cm) joined to a 1.6 cm handle (x in [-8, 2] cm), 2.4 cm
    # wide; one object (the height step 1.3 cm < 1.5 cm). Pushed along -x, the fingers meet the
    # blade's tip first: the push runs at half the blade's height, 1.5 mm -> the 2 mm floor, not
    # at 5 mm (half the handle's 1.6 cm, capped), which passes over the blade.
    def fill(X, Y):
        w = np.abs(Y) <= 0.012
        return np.where(w & (X >= 0.02) & (X <= 0.10), 0.003, np.where(w & (X >= -0.08) & (X < 0.02), 0.016, 0.0))

    hm = _hm(fill)
    plan = geometry.plan_push(hm, (0.06, 0.0), (-1.0, 0.0), Gripper(), length_m=0.13)
    assert plan["contact"][0] == pytest.approx(0.10, abs=RES)
    assert plan["contact"][2] == pytest.approx(0.002)
    # Pushed along +x the fingers meet the handle's end first: 5 mm.
    plan = geometry.plan_push(hm, (-0.04, 0.0), (1.0, 0.0), Gripper(), length_m=0.13)
    assert plan["contact"][0] == pytest.approx(-0.08, abs=RES)
    assert plan["contact"][2] == pytest.approx(0.005)


@pytest.mark.parametrize("theta", [-60, -20, 0, 35, 70])
def test_labels_and_robot_share_one_angle_convention(theta):
    """A part tilted by theta (counter-clockwise) has the same angles in its dataset labels as in the
    robot's box: the obb's long side and the PCA axis at theta + 90, the short side at theta."""
    from iga_jax.data.dataset import mask_axis, mask_boxes

    m = rect_mask(theta)
    box = geometry.rotated_box(m)
    bbox, obb = mask_boxes(m)
    _, axis = mask_axis(m)
    assert angle_diff(box.angle_deg, theta) <= 0.5
    assert angle_diff(obb["angle_deg"], theta + 90) <= 0.5 and angle_diff(axis, theta + 90) <= 0.5
    assert obb["size"] == [box.long_len, box.short_len] and obb["corners"] == box.corners.tolist()
    ys, xs = np.nonzero(m)
    assert bbox == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
    assert geometry.normalize_angle(-180.0) == 0.0 and math.copysign(1, geometry.normalize_angle(-180.0)) == 1


# --- pad faces, candidate points, turned pushes: pad faces, candidate points, turned pushes ------------------------------


def test_antipodal_needs_the_whole_pad_face_not_a_corner():
    # A 4 cm square 15 cm tall turned 45 deg (a diamond, corners at +-2.83 cm on the axes). Jaws
    # along x through its centre meet the two corner tips: the blurred outline there faces the pads
    # (its normal is the diagonal's, along x), so the centre line alone passes. On the lines 8 mm to
    # either side (0.4 of the 2 cm pad) the edges are 8 mm back from the tips (45 deg), more than
    # 8 x tan 25 + 2.5 (a cell) = 6.2 mm: refused. Jaws at 45 deg close on two faces: held.
    hm = _hm(lambda X, Y: np.where(np.abs(X) + np.abs(Y) <= 0.02 * math.sqrt(2), 0.15, 0.0))
    grad = geometry.occupancy_gradient(hm, 0.13, 0.004)
    pads = dict(occupied_thr=0.134, pad_width_m=Gripper().finger_width_m)
    corners = geometry.fit_jaws(hm, (0.0, 0.0), 0.13, 0.0, Gripper())
    assert corners.ok and corners.width_m == pytest.approx(0.04 * math.sqrt(2), abs=1.5 * RES)
    assert geometry.antipodal(hm, corners, grad)
    assert not geometry.antipodal(hm, corners, grad, **pads)
    faces = geometry.fit_jaws(hm, (0.0, 0.0), 0.13, 45.0, Gripper())
    assert faces.ok and faces.width_m == pytest.approx(0.04, abs=1.5 * RES)
    assert geometry.antipodal(hm, faces, grad, **pads)


def test_region_grasp_moves_along_the_part_when_its_best_point_has_no_grasp():
    # A handle bar 1.4 cm wide (|y| <= 7 mm), 8 cm tall, along x from 0.5 to 6 cm, its root against a
    # body 9 cm tall at x <= 2 mm, |y| <= 3 cm; the affordance highest next to the body (score
    # falling with x). The best point is the deepest cell nearest the body, x < 1.2 cm: across the
    # bar the fingers (2 cm wide: x +- 1 cm, |y| in [1.1, 2.9] cm) would land on the body, along it the
    # run goes through the body (wider than the stroke). The next candidates (>= 1 cm apart, by
    # affordance) are tried until one has room and its pads stay 1 cm from the body
    # (GRASP_CLEARANCE_WANTED_M): the fingers' edge (x - 1 cm) at least 1 cm beyond the body's
    # last cell (x < 2.5 mm), the jaws across the bar, z = 8 - 2 cm.
    def fill(X, Y):
        bar = (X >= 0.005) & (X <= 0.06) & (np.abs(Y) <= 0.007)
        body = (X <= 0.002) & (X >= -0.05) & (np.abs(Y) <= 0.03)
        return np.where(body, 0.09, np.where(bar, 0.08, 0.0))

    hm = _hm(fill)
    n = hm.height.shape[0]
    X = hm.x0 + (np.arange(n) + 0.5) * RES
    bar = (hm.height == 0.08) & (X[None, :] >= 0.005)
    rc = geometry.RegionCells(bar, bar, np.where(bar, 1.0 - X[None, :], 0.0))
    point, _ = geometry.best_point(hm, rc)
    assert point[0] < 0.012
    with pytest.raises(SafetyRefusal, match="land on a surface 9.0 cm"):
        geometry.plan_map_grasp(hm, point, 0.08, Gripper(), z_offset=0.02, region_top=bar)
    fit, q, top = geometry.plan_region_grasp(hm, rc, Gripper(), z_offset=0.02)
    assert top == pytest.approx(0.08) and fit.z_tip == pytest.approx(0.06)
    assert abs(fit.angle_deg) == pytest.approx(90.0, abs=10.0)
    assert fit.centre_xy[0] - Gripper().finger_width_m / 2 >= 0.0025 + geometry.GRASP_CLEARANCE_WANTED_M - RES
    assert geometry.pad_clearance(hm, fit, bar, Gripper()) >= geometry.GRASP_CLEARANCE_WANTED_M
    assert float(np.linalg.norm(q - point)) >= geometry.GRASP_CANDIDATE_SPACING_M - 1e-9


def test_pad_clearance_is_the_distance_from_the_pads_to_what_is_not_the_part():
    # The 1.4 cm bar along x (|y| <= 7 mm, 8 cm tall), a 10 cm wall at x <= edge; jaws across the bar
    # at x = 3 cm: each pad spans x in [2, 4] cm. By hand, on the 2.5 mm grid: the pads' nearest cell
    # is centred at x = 2.125 cm, the wall's last at edge - 1.25 mm: the clearance is their distance.
    for edge, want in ((0.0, 0.0225), (0.015, 0.0075)):
        hm = _hm(lambda X, Y, e=edge: np.where(X <= e, 0.10, np.where((np.abs(Y) <= 0.007) & (X > e) & (X <= 0.06), 0.08, 0.0)))
        bar = hm.height == 0.08
        fit = geometry.fit_jaws(hm, (0.03, 0.0), 0.06, 90.0, Gripper(), 0.08)
        assert fit.ok
        assert geometry.pad_clearance(hm, fit, bar, Gripper()) == pytest.approx(want, abs=1e-6)
    # Nothing but the part above the fingertips: the cap.
    hm = _hm(lambda X, Y: np.where((np.abs(Y) <= 0.007) & (np.abs(X) <= 0.06), 0.08, 0.0))
    fit = geometry.fit_jaws(hm, (0.03, 0.0), 0.06, 90.0, Gripper(), 0.08)
    assert geometry.pad_clearance(hm, fit, hm.height == 0.08, Gripper()) == 0.03


def test_push_blocked_on_every_line_is_turned_within_the_instruction():
    # The 6 cm cylinder 8 cm high at (5, 2) cm pushed along +x, a 5 cm wall (under the palm) behind it at x <= 1.2 cm,
    # y in [0, 5] cm. Straight, the lines 0, +-1 and +-2 cm aside (a narrow object: within 2 cm) put
    # the closed fingers (1.2 cm either side of the line) over y in [-1.2, 5.2] cm, on the wall all
    # along the approach search: refused. Turned by +-10 deg still on the wall; turned by +20 deg
    # with the line 1 cm to its right, the approach is at y < 0, the fingers' footprint clear of it.
    def fill(X, Y):
        cyl = np.hypot(X - 0.05, Y - 0.02) <= 0.03
        wall = (X >= -0.10) & (X <= 0.012) & (Y >= 0.0) & (Y <= 0.05)
        return np.where(wall, 0.05, np.where(cyl, 0.08, 0.0))

    hm = _hm(fill)
    with pytest.raises(SafetyRefusal, match="blocked"):
        geometry.plan_push(hm, (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13)
    plan = geometry.plan_push_turning(hm, (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13)
    assert plan["turned_deg"] == 20.0 and plan["line_offset_m"] == pytest.approx(-0.01)
    t = math.radians(20.0)
    assert plan["direction"][:2] == pytest.approx([math.cos(t), math.sin(t)], abs=1e-9)
    # The footprint's far corner across the push: approach y + 1.2 cm x cos 20 + 1 cm x sin 20 < 0.
    assert plan["approach"][1] + Gripper().finger_thickness_m * math.cos(t) + Gripper().finger_width_m / 2 * math.sin(t) < 0.0
    # The contact is the cylinder's back edge on that line (3 cm from its axis, within a cell).
    assert math.hypot(plan["contact"][0] - 0.05, plan["contact"][1] - 0.02) == pytest.approx(0.03, abs=RES)
    # Beyond the turns an instruction allows, the push stays refused.
    with pytest.raises(SafetyRefusal, match="turned by"):
        geometry.plan_push_turning(hm, (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13, turns=(10.0, -10.0))


def _table_view():
    """A camera at (0, 0, 0.6) m looking at (0.6, 0, 0) on a flat table z = 0: K, T, the depth image."""
    K = geometry.Intrinsics(640, 480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)
    f = np.array([0.6, 0.0, -0.6]) / math.hypot(0.6, 0.6)
    right = np.array([0.0, -1.0, 0.0])
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, f], 1)
    T[:3, 3] = [0.0, 0.0, 0.6]
    uu, vv = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays_z = T[2, 0] * (uu - K.cx) / K.fx + T[2, 1] * (vv - K.cy) / K.fy + T[2, 2]
    depth = np.where(rays_z < 0, -0.6 / np.minimum(rays_z, -1e-9), 0.0).astype(np.float32)
    return K, T, depth


def test_push_toward_a_place_aims_at_it_in_3d_not_at_the_start_depth():
    # On the table, the push starts at A = (0.5, 0, 0) toward the place B = (0.7, 0.1, 0) (a goal
    # object's box centre). By hand the direction is (0.2, 0.1) / |(0.2, 0.1)| = (0.894, 0.447).
    # B's pixel taken at A's depth is another point of B's ray, nearer the camera: a different
    # direction (the old behaviour, still right for a direction word's synthetic end pixel).
    K, T, depth = _table_view()
    a = geometry.project(K, T, [0.5, 0.0, 0.0])
    b = geometry.project(K, T, [0.7, 0.1, 0.0])
    frame, kw = geometry.DepthFrame(depth, K, T, radius=1, max_depth=3.0, min_valid=5), dict(z_offset=0.0, length_m=0.13)
    start = (int(round(a[0])), int(round(a[1])))
    place = geometry.push_3d(start, tuple(b), frame, end_is_place=True, **kw)
    assert place["direction"][:2] == pytest.approx([0.2 / math.hypot(0.2, 0.1), 0.1 / math.hypot(0.2, 0.1)], abs=0.01)
    ray = geometry.push_3d(start, tuple(b), frame, **kw)
    off = math.degrees(math.acos(float(np.clip(np.dot(ray["direction"][:2], place["direction"][:2]), -1, 1))))
    assert off > 5.0


def test_a_region_narrower_than_the_wall_still_holds_the_wall():
    """A model's blob on a bowl's 1.2 cm wall (here 4 mm across, in its middle) leaves the wall's
    edges, where the pads first touch, outside the region: they are the same surface, within
    GRASP_REGION_REACH_M, and no higher than the wall's top, so the grasp is the wall's."""
    hm = _hm(lambda X, Y: np.where((np.hypot(X, Y) <= 0.06) & (np.hypot(X, Y) >= 0.048), 0.05, 0.0))
    n = hm.height.shape[0]
    c = hm.x0 + (np.arange(n) + 0.5) * RES
    X, Y = np.meshgrid(c, c)
    blob = (np.abs(np.hypot(X, Y) - 0.054) <= 0.002) & (np.abs(Y) <= 0.004)
    fit = geometry.fit_jaws(hm, (0.054, 0.0), 0.03, 0.0, Gripper(), 0.05, blob)
    assert fit.ok and fit.width_m == pytest.approx(0.012, abs=RES)
    # Without the part's top the reach does not apply: the old rule refuses the same blob.
    old = geometry.fit_jaws(hm, (0.054, 0.0), 0.03, 0.0, Gripper(), None, blob)
    assert not old.ok and old.why == "the pads would touch another part first"
    # Farther than the reach, an edge is no longer the region's: a 3 cm wall (4 to 7 cm) with the same
    # blob at 5.5 cm leaves both edges 1.3 cm away, beyond the 5 mm reach plus the pads' 3.75 mm.
    wide = _hm(lambda X, Y: np.where((np.hypot(X, Y) <= 0.07) & (np.hypot(X, Y) >= 0.04), 0.05, 0.0))
    mid = (np.abs(np.hypot(X, Y) - 0.055) <= 0.002) & (np.abs(Y) <= 0.004)
    far = geometry.fit_jaws(wide, (0.055, 0.0), 0.03, 0.0, Gripper(), 0.05, mid)
    assert not far.ok and far.why == "the pads would touch another part first"


def test_the_reach_never_takes_a_cap_over_the_shoulder_it_covers():
    """Region: a bottle's shoulder (10 cm); a 3 cm cap stands 3 cm over it. Above the shoulder the
    jaws would close on the cap, whose edge is within the reach of the shoulder's cells but higher
    than the part's top: the pads would touch another part first, as before."""
    hm = _hm(lambda X, Y: np.where(np.hypot(X, Y) <= 0.015, 0.13, np.where(np.hypot(X, Y) <= 0.035, 0.10, 0.0)))
    shoulder = np.isclose(hm.height, 0.10)
    fit = geometry.fit_jaws(hm, (0.0, 0.0), 0.11, 0.0, Gripper(), 0.10, shoulder)
    assert not fit.ok and fit.why == "the pads would touch another part first"
    body = geometry.fit_jaws(hm, (0.0, 0.0), 0.08, 0.0, Gripper(), 0.10, shoulder)  # below the shoulder: the body's 7 cm
    assert body.width_m == pytest.approx(0.07, abs=2 * RES) and body.why != "the pads would touch another part first"


def _model_height_map(prims) -> geometry.HeightMap:
    """A height map of upright box and cylinder primitives (object frame = base frame): per cell the top of the highest."""
    def fill(X, Y):
        h = np.zeros_like(X)
        for p in prims:
            if not p.collide:
                continue
            if p.kind == "box":
                inside = (np.abs(X - p.xyz[0]) <= p.dims[0] / 2) & (np.abs(Y - p.xyz[1]) <= p.dims[1] / 2)
                top = p.xyz[2] + p.dims[2] / 2
            else:
                inside = np.hypot(X - p.xyz[0], Y - p.xyz[1]) <= p.dims[0]
                top = p.xyz[2] + p.dims[1] / 2
            h = np.where(inside, np.maximum(h, top), h)
        return h

    return _hm(fill)


@pytest.mark.parametrize("name", ["box_cube", "box_shoe", "box_flat"])
def test_box_lid_is_pinched_by_its_knob_or_bar_within_the_stroke(name):
    # Every box model at the largest scale jitter: the lid is 10-19 cm wide, more than the 8.5 cm
    # stroke, but its knob or bar is pinched across (the map rule at the lid's centre, its top the grip's).
    from iga_jax.data.sim import objects

    parts = dict(objects.lift(objects.MODELS[name].parts(1.12)))
    hm = _model_height_map(parts["body"] + parts["lid"])
    top = float(hm.height.max())
    fit = geometry.plan_map_grasp(hm, (0.0, 0.0), top, Gripper(), z_offset=0.02)
    assert fit.ok and fit.opening_m <= Gripper().stroke_m
    assert fit.width_m <= 0.03
    plate = parts["lid"][0]  # the lid itself; the knob or bar follows it
    lid_top = plate.xyz[2] + plate.dims[2] / 2
    assert fit.z_tip > lid_top  # the fingertips stay above the lid they would otherwise land on
    # The lid alone (no grip on it) is what the generator used to make: no grasp can close on it.
    plain = _model_height_map(parts["body"] + [plate])
    with pytest.raises(SafetyRefusal, match="stroke"):
        geometry.plan_map_grasp(plain, (0.0, 0.0), lid_top, Gripper(), z_offset=0.02)


def test_push_from_an_approach_farther_back_still_moves_the_object_the_full_length():
    # The 6 cm cylinder of test_push_plan_starts_behind_the_object_through_its_centre, and a 3 cm
    # high block 1-3 cm behind its back edge: the closed fingers find room only behind the block.
    def fill(X, Y):
        cyl = np.hypot(X - 0.05, Y - 0.02) <= 0.03
        block = (X >= -0.012) & (X <= 0.01) & (np.abs(Y - 0.02) <= 0.05)
        return np.where(cyl, 0.08, np.where(block, 0.03, 0.0))

    plan = geometry.plan_push(_hm(fill), (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13)
    assert plan["contact"][0] == pytest.approx(0.02, abs=RES)
    gap = plan["contact"][0] - plan["approach"][0]
    assert gap > 0.02  # by hand: the fingers' 1 cm half-width clears the block at x <= -2.2 cm
    # The object is pushed 13 - 1.5 = 11.5 cm past its contact, as from the usual approach; the line
    # is longer by the extra distance (it used to be 13 cm from the approach: 13 - gap of push).
    assert plan["end"][0] - plan["contact"][0] == pytest.approx(0.13 - geometry.PUSH_CLEARANCE_M, abs=1e-9)
    assert plan["length_m"] == pytest.approx(0.13 - geometry.PUSH_CLEARANCE_M + gap, abs=1e-9)


def test_push_line_runs_through_the_volume_centroid_not_the_footprints():
    # A spatula lying along x: a 4 mm plate (head, x in [0, 8] cm, 6 cm wide) and a 1.2 cm bar
    # (handle, x in [-16, 0] cm, 2 cm wide). Pushed along +y (across it), the line must pass its
    # centre of mass, or the push spins it. By hand (uniform density, volume under the surface):
    # head 8 x 6 x 0.4 = 19.2 cm^3 at x = 4, handle 16 x 2 x 1.2 = 38.4 cm^3 at x = -8 -> x = -4 cm.
    # The footprint's centroid (head 48 cm^2, handle 32 cm^2) would be at x = -0.8 cm, 3.2 cm off.
    def fill(X, Y):
        head = (X >= 0.0) & (X <= 0.08) & (np.abs(Y) <= 0.03)
        handle = (X >= -0.16) & (X < 0.0) & (np.abs(Y) <= 0.01)
        return np.where(handle, 0.012, np.where(head, 0.004, 0.0))

    plan = geometry.plan_push(_hm(fill), (0.04, 0.0), (0.0, 1.0), Gripper(), length_m=0.13)
    assert plan["object_centre"][0] == pytest.approx(-0.04, abs=2 * RES)
    assert plan["contact"][0] == pytest.approx(-0.04, abs=2 * RES)


def test_map_rule_low_part_beside_a_flat_surface_is_closed_on_from_a_shallower_bite():
    # A 1.7 cm high, 2 cm wide bar (a spatula's handle) along x, and a 4 mm plate (its head, or a
    # flat neighbour) along its whole +y side. The 2 cm bite puts the fingertips on the table, where
    # the +y finger would land on the plate in every jaw direction that fits the stroke; the 1 cm
    # bite holds them at 7 mm, over the plate (4 mm, less than 7 - 1 mm clearance). The rule must
    # go on to that bite after the table-level one (it used to stop there and refuse).
    def fill(X, Y):
        bar = (np.abs(Y) <= 0.01) & (np.abs(X) <= 0.06)
        plate = (Y > 0.01) & (Y <= 0.05) & (np.abs(X) <= 0.07)
        return np.where(bar, 0.017, np.where(plate, 0.004, 0.0))

    fit = geometry.plan_map_grasp(_hm(fill), (0.0, 0.0), 0.017, Gripper(), z_offset=0.02)
    assert fit.ok and fit.z_tip == pytest.approx(0.007)
    assert abs(abs(fit.angle_deg) - 90.0) <= 10.0 and fit.width_m == pytest.approx(0.02, abs=RES)
    assert max(fit.finger_top_m) == pytest.approx(0.004)


def test_push_approach_beside_a_tall_neighbour_keeps_the_palm_clear():
    # The 6 cm cylinder of test_push_plan_starts_behind_the_object_through_its_centre, and a 12 cm
    # tall bottle (2 cm radius) 4 cm to the side of the usual approach (x = 0.5, y = 6 cm). The
    # closed fingers' footprint (1.2 cm across) is clear there, but the palm spans the stroke
    # (+-5.45 cm across the push) 6 cm above the fingertips and would come down on the bottle: the
    # approach moves to a line where the palm is clear, never onto the bottle.
    def fill(X, Y):
        cyl = np.hypot(X - 0.05, Y - 0.02) <= 0.03
        bottle = np.hypot(X - 0.005, Y - 0.06) <= 0.02
        return np.where(cyl, 0.08, np.where(bottle, 0.12, 0.0))

    hm = _hm(fill)
    plan = geometry.plan_push(hm, (0.05, 0.02), (1.0, 0.0), Gripper(), length_m=0.13)
    a = np.asarray(plan["approach"][:2])
    palm = geometry.push._palm_top(hm, a, np.array([1.0, 0.0]), Gripper())
    assert palm < plan["approach"][2] + Gripper().finger_length_m - geometry.PUSH_PALM_CLEARANCE_M
    assert not (plan["line_offset_m"] == 0.0 and plan["approach"][0] == pytest.approx(0.005, abs=RES))


def _top_down_view(fill, centre=(0.5, 0.0), height=0.8):
    """A camera `height` above `centre` looking straight down at surfaces fill(x, y) -> z: K, T, depth."""
    K = geometry.Intrinsics(640, 480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)
    T = np.array([[1, 0, 0, centre[0]], [0, -1, 0, centre[1]], [0, 0, -1, height], [0, 0, 0, 1]], float)
    uu, vv = np.meshgrid(np.arange(640.0), np.arange(480.0))
    # A vertical ray: z = height - surface; iterate once (the surface under the ray's foot at table height).
    x = centre[0] + (uu - K.cx) / K.fx * height
    y = centre[1] - (vv - K.cy) / K.fy * height
    z = height - fill(x, y)
    x = centre[0] + (uu - K.cx) / K.fx * z
    y = centre[1] - (vv - K.cy) / K.fy * z
    return K, T, (height - fill(x, y)).astype(np.float32)


def test_push_map_holds_a_long_tool_pushed_by_its_head_whole():
    # A spatula along x: a 4 mm head (x 62-70 cm, 6 cm wide) and a 1.2 cm handle (x 44-62 cm, 2 cm
    # wide), pushed along +y at its head (66, 0) cm. By hand (volume under the surface): head
    # 8 x 6 x 0.4 = 19.2 cm^3 at x = 66, handle 18 x 2 x 1.2 = 43.2 cm^3 at x = 53: x = 57 cm. A
    # +-16 cm map around the head cuts the handle at x = 50 (28.8 cm^3 at 56): x = 60 cm, 3 cm toward
    # the head, and the tool turns away from the line.
    def fill(X, Y):
        head = (X >= 0.62) & (X <= 0.70) & (np.abs(Y) <= 0.03)
        handle = (X >= 0.44) & (X < 0.62) & (np.abs(Y) <= 0.01)
        return np.where(handle, 0.012, np.where(head, 0.004, 0.0))

    K, T, depth = _top_down_view(fill)
    start = geometry.project(K, T, [0.66, 0.0, 0.004])
    end = geometry.project(K, T, [0.66, 0.1, 0.004])
    plan = geometry.push_3d_planned((int(round(start[0])), int(round(start[1]))), (float(end[0]), float(end[1])), geometry.DepthFrame(depth, K, T, radius=1, max_depth=3.0, min_valid=3), Gripper(),
                                    length_m=0.13)
    assert plan["object_centre"][0] == pytest.approx(0.57, abs=0.006)
    # A longer handle (x 30-62 cm: 36 cm from the point, beyond the +-24 cm map): the map is built
    # again around the object. By hand: handle 32 x 2 x 1.2 = 76.8 cm^3 at x = 46 -> x = 50 cm.
    def longer(X, Y):
        head = (X >= 0.62) & (X <= 0.70) & (np.abs(Y) <= 0.03)
        handle = (X >= 0.30) & (X < 0.62) & (np.abs(Y) <= 0.01)
        return np.where(handle, 0.012, np.where(head, 0.004, 0.0))

    K, T, depth = _top_down_view(longer)
    plan = geometry.push_3d_planned((int(round(start[0])), int(round(start[1]))), (float(end[0]), float(end[1])), geometry.DepthFrame(depth, K, T, radius=1, max_depth=3.0, min_valid=3), Gripper(),
                                    length_m=0.13)
    assert plan["object_centre"][0] == pytest.approx(0.50, abs=0.006)


# --- the package: one module per concern, the old names kept, one camera model -------------------------

# Every public name the single-module deploy/geometry.py had: `from iga_jax.deploy.geometry import X` keeps working.
OLD_NAMES = """GRASP_BITES_M GRASP_CANDIDATES GRASP_CANDIDATE_ANGLES GRASP_CANDIDATE_SPACING_M GRASP_CLEARANCE_M
GRASP_CLEARANCE_WANTED_M GRASP_FRICTION_CONE_DEG GRASP_HEIGHT_TOL_M GRASP_MARGINS_M GRASP_PAD_LINES_FRAC GRASP_REGION_REACH_M
GRASP_REGION_STEP_M GRASP_TABLE_CLEARANCE_M HEIGHT_MAP_HALF_M HEIGHT_MAP_RES_M HeightMap Intrinsics JawFit PUSH_APPROACH_SEARCH_M
PUSH_CLEARANCE_M PUSH_CONTACT_DEPTH_M PUSH_HEIGHT_M PUSH_HEIGHT_STEP_M PUSH_NEAR_OFFSET_M PUSH_OBJECT_MIN_M PUSH_OFFSETS_M
PUSH_OFFSET_HALF_WIDTH_FRAC PUSH_TURNS_DEG PUSH_VIEW_MARGIN_PX RegionCells RotatedBox antipodal base_angle base_points best_point
candidate_points deproject fit_jaws grasp_2d grasp_3d grasp_3d_map height_map local_top normalize_angle occupancy_gradient
pad_clearance plan_map_grasp plan_push plan_push_turning plan_region_grasp project push_2d push_3d push_3d_planned region_cells
robust_depth rotated_box supported_point to_base unit""".split()


def test_the_package_keeps_every_name_and_the_camera_is_the_one_model():
    import importlib

    from iga_jax import camera

    for name in OLD_NAMES:
        assert hasattr(geometry, name), name
    for mod in ("camera", "records", "heightmap", "grasp", "push"):
        importlib.import_module(f"iga_jax.deploy.geometry.{mod}")
    assert geometry.Intrinsics is camera.Intrinsics and geometry.project is camera.project
    assert geometry.deproject is camera.deproject and geometry.to_base is camera.to_base


def test_the_height_maps_points_are_the_camera_models_deprojection():
    # base_points computes in float32 for speed; it is the same model as deproject + to_base.
    K, T, depth = _table_view()
    pts, idx = geometry.base_points(depth, K, T, 3.0)
    v, u = np.divmod(idx, depth.shape[1])
    ref = geometry.to_base(T, geometry.deproject(K, u.astype(float), v.astype(float), depth.reshape(-1)[idx].astype(float)))
    np.testing.assert_allclose(pts, ref.T, atol=2e-6)
    assert np.abs(pts[:, 2]).max() < 1e-5  # _table_view is the table z = 0 seen from 0.6 m
