"""The robot side's depth pre-processing (deploy/depth.py) and the height map's noise-scaled checks,
on synthetic frames ray-cast from boxes on a table and read through the D435 model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iga_jax.closedloop.sensor import get_sensor, noisy_depth
from iga_jax.deploy import depth as D
from iga_jax.deploy import geometry
from iga_jax.errors import SafetyRefusal
from iga_jax.gripper import Gripper

D435 = get_sensor("d435")


def _camera(height=0.75, look_x=0.35):
    """640x480, f = 600 px, at (0, 0, height) looking at (look_x, 0, 0): ~0.8 m to the table."""
    K = geometry.Intrinsics(640, 480, fx=600.0, fy=600.0, cx=320.0, cy=240.0)
    f = np.array([look_x, 0.0, -height]) / math.hypot(look_x, height)
    right = np.array([0.0, -1.0, 0.0])
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, f], 1)
    T[:3, 3] = [0.0, 0.0, height]
    return K, T


def _render(K, T, boxes):
    """(depth [H, W] metres along the optical axis, index [H, W]: -1 table, i box i) of axis-aligned
    boxes ((x0, x1), (y0, y1), (z0, z1)) on the table z = 0, by ray casting (slab method)."""
    uu, vv = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    ray_c = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones_like(uu)], -1)  # z = 1 along the axis
    ray = ray_c @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ray[..., 2] < 0, -o[2] / ray[..., 2], np.inf)
        idx = np.full(t.shape, -1)
        for i, b in enumerate(boxes):
            lo = np.full(t.shape, -np.inf)
            hi = np.full(t.shape, np.inf)
            for a in range(3):
                t0 = (b[a][0] - o[a]) / ray[..., a]
                t1 = (b[a][1] - o[a]) / ray[..., a]
                lo = np.maximum(lo, np.minimum(t0, t1))
                hi = np.minimum(hi, np.maximum(t0, t1))
            hit = (lo <= hi) & (lo > 0) & (lo < t)
            t = np.where(hit, lo, t)
            idx = np.where(hit, i, idx)
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32), idx


def _d435(depth, seed):
    rgb = np.full(depth.shape + (3,), 128, np.uint8)
    return noisy_depth(D435, rgb, depth, np.random.default_rng(seed))[0]


def test_noise_estimate_recovers_the_stereo_law_and_is_zero_on_exact_depth():
    K, T = _camera()
    depth, _ = _render(K, T, [((0.3, 0.4), (-0.05, 0.05), (0.0, 0.05))])
    assert D.estimate_noise(depth) == pytest.approx(0.0, abs=1e-5)
    for seed in (0, 1):
        c = D.estimate_noise(_d435(depth, seed))
        assert c == pytest.approx(float(D435.depth_sigma(1.0)), rel=0.1)


def test_exact_depth_passes_through_unchanged():
    K, T = _camera()
    depth, _ = _render(K, T, [((0.3, 0.4), (-0.05, 0.05), (0.0, 0.05))])
    clean = D.clean_depth(depth)
    assert not clean.smoothed and clean.flying == 0
    assert np.array_equal(clean.depth, depth)


def test_flying_pixels_at_a_depth_edge_are_rejected_and_a_1cm_step_is_kept():
    K, T = _camera()
    boxes = [((0.30, 0.40), (-0.12, -0.02), (0.0, 0.06)),  # 6 cm: its edges fly
             ((0.30, 0.40), (0.03, 0.13), (0.0, 0.01))]  # a real 1 cm step
    depth, idx = _render(K, T, boxes)
    raw = _d435(depth, 3)
    clean = D.clean_depth(raw)
    assert clean.smoothed and clean.flying > 100

    def off(d, tol):
        return int(((np.abs(d - depth) > tol) & (d > 0)).sum())

    # Readings more than 2 cm off the true surface float in mid-air between the box and the table.
    assert off(raw, 0.02) > 100
    assert off(clean.depth, 0.02) <= 5
    # The interior noise is cut (5x5 edge-preserving mean) ...
    inner = (clean.depth > 0) & (raw > 0)
    assert np.sqrt(np.mean((clean.depth - depth)[inner] ** 2)) < 0.5 * np.sqrt(np.mean((raw - depth)[inner] ** 2))
    # ... and the 1 cm step survives in the height map: its top 1 cm above the table to 2 mm.
    pts, _ = geometry.base_points(clean.depth, K, T, 2.0)
    hm = geometry.height_map(pts, (0.35, 0.0))
    assert hm.ground == pytest.approx(0.0, abs=0.002)
    step = hm.sample(np.array([[0.35, 0.08], [0.33, 0.06], [0.37, 0.10]]))
    assert step == pytest.approx([0.01] * 3, abs=0.002)
    # The map knows its own noise: well below the raw 2 mm, above the exact map's 0.
    assert 0.0 < hm.noise < 0.0015
    exact = geometry.height_map(geometry.base_points(depth, K, T, 2.0)[0], (0.35, 0.0))
    assert exact.noise == pytest.approx(0.0, abs=1e-6)


def test_small_holes_inside_a_surface_are_filled_and_the_gap_at_an_edge_is_not():
    K, T = _camera()
    depth, idx = _render(K, T, [((0.30, 0.40), (-0.05, 0.05), (0.0, 0.06))])
    noisy = depth + np.random.default_rng(0).normal(0, 0.002, depth.shape).astype(np.float32)
    noisy[240, 320] = 0.0  # one pixel dropped on the box's top
    edge = np.argwhere(np.diff(idx, axis=0) != 0)
    v, u = edge[len(edge) // 2]
    noisy[v : v + 2, u] = 0.0  # the two pixels across the box's front edge
    out, n = D.fill_small_holes(noisy, float(D435.depth_sigma(1.0)), 2.0)
    assert out[240, 320] == pytest.approx(depth[240, 320], abs=0.004)
    assert out[v, u] == 0.0 or out[v + 1, u] == 0.0


def _handle_scene():
    """A 1.4 cm bar 2 cm high, 3.5 cm beside a 7 cm tall body: the bar is the part to grasp."""
    return [((0.32, 0.46), (0.013, 0.027), (0.0, 0.02)), ((0.30, 0.48), (-0.06, -0.015), (0.0, 0.07))]


def _plan(depth, K, T, region):
    vv, uu = np.nonzero(region)
    k = len(vv) // 2
    peak = (int(uu[k]), int(vv[k]))
    aff = region.astype(np.float32)
    return geometry.grasp_3d_map(aff, region, peak, geometry.DepthFrame(depth, K, T, radius=5, max_depth=2.0, min_valid=15), Gripper(), z_offset=0.02)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_grasp_planned_on_exact_depth_also_plans_under_d435_noise(seed):
    K, T = _camera()
    depth, idx = _render(K, T, _handle_scene())
    region = idx == 0
    ideal = _plan(depth, K, T, region)
    clean = D.clean_depth(_d435(depth, seed))
    noisy = _plan(clean.depth, K, T, region)
    # The same grasp to within the camera's millimetres: on the bar's axis (anywhere along it: the
    # affordance is flat), across it, fingertips below its top.
    for a in (ideal, noisy):
        x, y, _ = a["position"]
        assert 0.32 < x < 0.46 and abs(y - 0.02) < 0.004
    assert abs(geometry.normalize_angle(noisy["angle_deg"] - ideal["angle_deg"])) < 15.0
    assert noisy["surface_height"] == pytest.approx(0.02, abs=0.003)
    assert noisy["position"][2] < noisy["surface_height"] - 0.005


def test_the_landing_check_reads_noise_on_the_table_as_the_table_but_not_a_neighbour():
    # A flat 5 mm plate beside a 4 cm block 1.2 cm away: the finger over the plate's far side lands on
    # the table (noise there is no obstacle), and one over the block is still refused.
    res = geometry.HEIGHT_MAP_RES_M
    n = int(round(2 * geometry.HEIGHT_MAP_HALF_M / res))
    X, Y = np.meshgrid((np.arange(n) + 0.5) * res - 0.16, (np.arange(n) + 0.5) * res - 0.16)
    rng = np.random.default_rng(0)
    h = np.where((np.abs(X) < 0.01) & (np.abs(Y) < 0.04), 0.005, 0.0) + rng.normal(0, 0.0008, X.shape)
    h = np.where((X > 0.03) & (X < 0.07) & (np.abs(Y) < 0.05), 0.04, h)
    level, noise, _ = geometry.table_level(h.ravel())
    hm = geometry.HeightMap(-0.16, -0.16, res, h, np.ones_like(h, bool), level, noise)
    assert noise == pytest.approx(0.0008, rel=0.25)
    fit = geometry.plan_map_grasp(hm, (0.0, 0.0), 0.005, Gripper(), z_offset=0.02)
    assert fit.ok and abs(geometry.normalize_angle(fit.angle_deg)) < 20  # across the plate, fingertips on the table
    # Without the noise-scaled tolerance the same map refuses: a finger "lands" on the table's noise.
    exact = geometry.HeightMap(-0.16, -0.16, res, h, np.ones_like(h, bool), level, 0.0)
    with pytest.raises(SafetyRefusal, match="a finger would land"):
        geometry.plan_map_grasp(exact, (0.0, 0.0), 0.005, Gripper(), z_offset=0.02)
