"""The D435 sensor model (closedloop/sensor.py): its statistics are the documented ones, its holes
are where a stereo camera has them, it is reproducible, and it never reaches the judge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iga_jax.closedloop.sensor import SENSORS, calibration_error, depth_edges, get_sensor, observe
from iga_jax.errors import ConfigError

D435 = SENSORS["d435"]
GREY = np.full((240, 320, 3), 128, np.uint8)


@pytest.mark.parametrize("z", [0.5, 1.5])
def test_depth_noise_matches_the_documented_model_at_two_distances(z):
    """sigma_z = z^2 * subpixel / (f * baseline), then 1 mm quantisation (variance + unit^2 / 12)."""
    depth = np.full(GREY.shape[:2], z, np.float32)
    seen = observe(D435, GREY, depth, np.eye(4), scene_seed=(0, 1), frame=3)
    d = seen.depth[seen.depth > 0].astype(np.float64)
    assert d.size > 0.99 * depth.size  # a flat, grey, edge-free plane keeps its readings
    sigma = z * z * 0.08 / (447.0 * 0.050)
    assert D435.depth_sigma(z) == pytest.approx(sigma)
    want_std = math.sqrt(sigma**2 + 0.001**2 / 12)
    assert d.std() == pytest.approx(want_std, rel=0.05)
    assert abs(d.mean() - z) < 4 * want_std / math.sqrt(d.size) + 1e-4  # unbiased (to the quantiser's half-unit)
    # Intel's datasheet figure: under 2% of the distance at 2 m.
    assert D435.depth_sigma(2.0) / 2.0 < 0.02
    assert np.allclose(np.round(d / 0.001) * 0.001, d, atol=1e-6)  # whole millimetres (z16)


def test_holes_appear_at_depth_edges_and_on_dark_surfaces_not_elsewhere():
    depth = np.full(GREY.shape[:2], 0.8, np.float32)
    depth[80:160, 100:200] = 0.7  # a 10 cm tall box seen from above
    rgb = GREY.copy()
    rgb[20:60, 20:80] = 5  # a black patch on the flat table
    seen = observe(D435, rgb, depth, np.eye(4), scene_seed=(0, 1), frame=0)
    edge = depth_edges(depth, D435.edge_jump_m, D435.edge_band_px)
    assert edge.sum() == 2 * (2 * 80 + 2 * 100) - 4  # one pixel each side of the box outline (4-neighbours: no outer corners)
    hole = seen.depth == 0
    assert hole[edge].mean() == pytest.approx(D435.edge_hole_p, abs=0.08)
    assert hole[20:60, 20:80].mean() == pytest.approx(D435.dark_hole_p, abs=0.06)
    flat = np.ones_like(hole)
    flat[70:170, 90:210] = False
    flat[15:65, 15:85] = False
    assert hole[flat].mean() == 0.0
    # Flying pixels: the edge pixels that keep a reading lie between the two sides, not beyond.
    kept = edge & ~hole
    assert ((seen.depth[kept] >= 0.699) & (seen.depth[kept] <= 0.801)).all()


def test_same_seed_same_noise_other_frame_other_noise_one_calibration_per_scene():
    depth = np.full(GREY.shape[:2], 0.8, np.float32)
    a = observe(D435, GREY, depth, np.eye(4), scene_seed=(7, 2), frame=4)
    b = observe(D435, GREY, depth, np.eye(4), scene_seed=(7, 2), frame=4)
    c = observe(D435, GREY, depth, np.eye(4), scene_seed=(7, 2), frame=5)
    other = observe(D435, GREY, depth, np.eye(4), scene_seed=(7, 3), frame=4)
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.T_base_camera, b.T_base_camera)
    assert not np.array_equal(a.depth, c.depth)
    assert np.array_equal(a.T_base_camera, c.T_base_camera)  # the calibration belongs to the scene, not the frame
    assert not np.allclose(a.T_base_camera, other.T_base_camera)
    # Its size over many scenes: millimetres and a fraction of a degree, as configured.
    errs = [calibration_error(D435, (None, k)) for k in range(400)]
    t = np.array([E[:3, 3] for E in errs])
    ang = np.array([math.degrees(math.acos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))) for E in errs])
    assert t.std(0) == pytest.approx([0.002] * 3, rel=0.15)
    assert np.median(ang) == pytest.approx(0.2 * 1.54, rel=0.15)  # the median norm of three N(0, 0.2 deg) axes
    assert np.allclose(errs[0][:3, :3] @ errs[0][:3, :3].T, np.eye(3), atol=1e-12)  # rigid


def test_ideal_is_the_exact_frame_and_unknown_names_are_one_line():
    depth = np.random.default_rng(0).uniform(0.5, 1.0, GREY.shape[:2]).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    seen = observe(get_sensor("ideal"), GREY, depth, T, scene_seed=(0, 1), frame=0)
    assert np.array_equal(seen.depth, depth) and np.array_equal(seen.T_base_camera, T) and not seen.holes.any()
    with pytest.raises(ConfigError, match="--sensor: expected one of ideal, d435, found 'd455'"):
        get_sensor("d455")


def test_the_judge_measures_the_true_scene_whatever_the_sensor(monkeypatch):
    """One task, one fixed action, run under both sensors: the method is handed other depth and
    another calibration, and the judge's numbers are identical to the last digit."""
    pytest.importorskip("pybullet")
    from types import SimpleNamespace

    from iga_jax.closedloop import run as run_mod
    from iga_jax.closedloop.execute import Criteria
    from iga_jax.data.sim import eval_scene
    from iga_jax.deploy.controller import ControlResult, action_record

    sc, _, spec = eval_scene(1, tasks=20, width=320, height=240)
    task = next(t for t in sc["tasks"] if t["action"] == "push")
    target = next(o for o in sc["objects"] if o["id"] == task["target"])
    lo, hi = (np.asarray(v) for v in target["aabb_base"])
    d = np.asarray(task["goal"]["vector"][:2], np.float64)
    start = np.r_[(lo + hi)[:2] / 2 - d * (abs(d[0]) * (hi[0] - lo[0]) / 2 + abs(d[1]) * (hi[1] - lo[1]) / 2 + 0.02), 0.005]
    seen = []

    class Fixed:
        """A 'method' that records what it was handed and always acts the same (no guarded record:
        plain moves, so the sensor cannot reach the motion through the touch either)."""

        def act(self, obs):
            seen.append((obs.depth.copy(), obs.camera.T_base_camera.copy()))
            act = {"primitive": "push", "frame": "base", "units": "m", "start": start.tolist(), "end": (start + np.r_[d, 0] * 0.13).tolist(),
                   "direction": [*d.tolist(), 0.0], "length": 0.13}
            rec = action_record(action=act, target={"index": task["target"]}, planner={"planner": "fixed"}, timings_ms={}, overlay={})
            return SimpleNamespace(result=ControlResult(rec, np.zeros(obs.depth.shape, np.float32)), info=None)

    monkeypatch.setattr("iga_jax.deploy.overlay.render", lambda rgb, aff, result: rgb[..., ::-1].copy())
    outs = [run_mod.run_task(Fixed(), sc, spec, task, Criteria(), None, sensor=s, scene_seed=(None, 1)) for s in ("ideal", "d435")]
    assert not np.array_equal(seen[0][0], seen[1][0]) and not np.allclose(seen[0][1], seen[1][1])
    assert outs[0]["sensor"] == "ideal" and outs[1]["sensor"] == "d435" and outs[1]["missing_depth_px"] > 0
    assert outs[0]["success"] == outs[1]["success"] and outs[0]["reason"] == outs[1]["reason"]
    assert outs[0]["metrics"] == outs[1]["metrics"]
