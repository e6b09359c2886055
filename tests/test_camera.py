"""One camera model (iga_jax/camera.py): projection and deprojection invert each other, and the scene
generator's labels agree with what the controller deprojects from a rendered scene."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from iga_jax import camera
from iga_jax.data.records import Camera


def _rigid(rng: np.random.Generator) -> np.ndarray:
    """A random camera-to-base transform looking down at a table about 0.8 m below."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, [rng.uniform(0.2, 0.6), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.0)]
    return T


def test_projection_then_deprojection_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(20):
        K = camera.Intrinsics(640, 480, rng.uniform(300, 700), rng.uniform(300, 700), rng.uniform(280, 360), rng.uniform(200, 280))
        T = _rigid(rng)
        u, v, z = rng.uniform(0, 640), rng.uniform(0, 480), rng.uniform(0.2, 2.0)
        p = camera.to_base(T, camera.deproject(K, u, v, z))
        np.testing.assert_allclose(camera.project(K, T, p), [u, v], atol=1e-9)
        assert camera.to_camera(T, p)[2] == pytest.approx(z, abs=1e-12)  # the depth is along the optical axis
        # ... and the other way: a base point, projected, then deprojected at its depth, is itself.
        q = T[:3, 3] + T[:3, :3] @ [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(0.3, 1.5)]
        uv = camera.project(K, T, q)
        np.testing.assert_allclose(camera.to_base(T, camera.deproject(K, *uv, camera.to_camera(T, q)[2])), q, atol=1e-12)


def test_a_whole_depth_image_deprojects_as_each_pixel_does():
    rng = np.random.default_rng(1)
    K, T = camera.Intrinsics(8, 6, 5.0, 6.0, 3.5, 2.0), _rigid(rng)
    depth = rng.uniform(0.3, 1.0, (6, 8)).astype(np.float32)
    pts = camera.image_to_base(depth, K, T)
    assert pts.shape == (3, 6, 8)
    for v, u in [(0, 0), (5, 7), (2, 3)]:
        np.testing.assert_allclose(pts[:, v, u], camera.to_base(T, camera.deproject(K, u, v, float(depth[v, u]))), atol=1e-12)


def test_the_records_camera_is_the_model():
    K = camera.Intrinsics(640, 480, 600.0, 610.0, 320.0, 239.0)
    assert camera.Intrinsics.from_json(K.to_json()) == K
    rec = Camera.from_json({**K.to_json(), "cam_to_base": np.eye(4).tolist()})
    assert rec.intrinsics == K
    np.testing.assert_array_equal(rec.K, [[600.0, 0, 320.0], [0, 610.0, 239.0], [0, 0, 1]])
    assert Camera(640, 480).K is None and Camera(640, 480).intrinsics is None


def test_an_opengl_camera_becomes_the_model():
    pb = pytest.importorskip("pybullet")
    eye, target = [0.1, -0.2, 0.8], [0.5, 0.05, 0.0]
    view = pb.computeViewMatrix(eye, target, [1.0, 0.0, 0.0])
    proj = pb.computeProjectionMatrixFOV(45.0, 640 / 480, 0.1, 3.0)
    K, T = camera.from_opengl(view, proj, 640, 480, cx=320.0, cy=240.0)
    np.testing.assert_allclose(T[:3, 3], eye, atol=1e-6)  # the camera sits at the eye ...
    np.testing.assert_allclose(camera.project(K, T, target), [320.0, 240.0], atol=1e-3)  # ... and looks at the target
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6)
    assert K.fy == pytest.approx(240.0 / math.tan(math.radians(22.5)), rel=1e-6)  # the vertical field of view


@pytest.fixture(scope="module")
def rendered():
    """Three generated scenes, reloaded and rendered (exact float depth, as the ideal sensor gives it)."""
    pytest.importorskip("pybullet")
    from iga_jax.data.sim import scene as S

    out = []
    for seed in (0, 1, 2):
        sc, _, spec = S.generate("s", "train", np.random.default_rng([seed, 0]), S.SceneConfig(width=320, height=240))
        live = S.reload_scene(json.loads(json.dumps(spec)))
        try:
            _, depth, seg = live.render()
            bodies = dict(live.bodies)
        finally:
            live.close()
        out.append((sc, spec, depth, seg, bodies))
    return out


def _controller_camera(sc: dict):
    """The camera as the controller reads it: scene.json's camera as a CAM.json (closedloop/frame.py)."""
    from iga_jax.deploy.inputs import parse_camera

    c = dict(sc["camera"])
    c["T_base_camera"] = c.pop("cam_to_base")
    return parse_camera(c, "scene.json camera", None)


def _box_surface_error(b: dict, part: str, points: np.ndarray) -> np.ndarray | None:
    """Per point, its distance (m) to the surface of the part's boxes, placed by the generator's labels
    (model, scale, settled orientation and frame position); None for a part with any other primitive."""
    from iga_jax.data.sim import objects
    from iga_jax.data.sim.scene import quat_matrix

    prims = dict(objects.lift(objects.MODELS[b["model"]].parts(b["scale"])))[part]
    if any(p.kind != "box" for p in prims):
        return None
    R, t = np.asarray(quat_matrix(b["orientation"])), np.asarray(b["frame_position"])
    best = np.full(len(points), np.inf)
    for p in prims:
        axes = R @ objects.rpy_matrix(p.rpy)
        local = (points - (R @ np.asarray(p.xyz) + t)) @ axes
        e = np.abs(local) - np.asarray(p.dims) / 2
        signed = np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(1), 0)
        best = np.minimum(best, np.abs(signed))
    return best


def _part_errors(rendered, intrinsics_of) -> list[float]:
    """The median surface error of every box-only part seen in the scenes, deprojected by the
    controller (deploy.geometry.base_points, the height map's points) with intrinsics_of(camera)."""
    from iga_jax.data.sim.scene import decode_seg
    from iga_jax.deploy import geometry

    medians = []
    for sc, spec, depth, seg, bodies in rendered:
        cam = _controller_camera(sc)
        pts, idx = geometry.base_points(depth, intrinsics_of(cam.intrinsics), cam.T_base_camera, 3.0)
        at = np.full((depth.size, 3), np.nan)
        at[idx] = pts
        obj, link = decode_seg(seg)
        for b in spec["bodies"]:
            if b["kind"] != "parts" or b.get("distractor"):
                continue
            for li, part in b["links"].items():
                m = (obj == bodies[b["instance"]]) & (link == int(li))
                # Inside the silhouette: an edge pixel's depth may be the surface behind it.
                m = cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
                if m.sum() < 10:
                    continue
                err = _box_surface_error(b, part, at[m.ravel()])
                if err is not None:
                    medians.append(float(np.median(err)))
    return medians


def test_the_generators_labels_and_the_controllers_deprojection_agree_within_1mm(rendered):
    errs = _part_errors(rendered, lambda K: K)
    assert len(errs) >= 10, errs
    assert max(errs) < 0.001, errs
    # The check can tell: the principal point one pixel off (at the image centre, where TinyRenderer
    # does not sample) moves the points by more than a millimetre.
    off = _part_errors(rendered, lambda K: dataclasses.replace(K, cy=K.cy + 1.0))
    assert np.median(off) > 0.001, off
    # The table top (z = 0 in the base frame) deprojects to z = 0.
    from iga_jax.data.sim.scene import decode_seg
    from iga_jax.deploy import geometry

    for sc, _, depth, seg, _ in rendered:
        cam = _controller_camera(sc)
        table = (decode_seg(seg)[0] == 0).ravel()
        pts, idx = geometry.base_points(depth, cam.intrinsics, cam.T_base_camera, 3.0)
        assert np.abs(pts[table[idx], 2]).max() < 0.001


def test_the_goal_pixel_label_is_where_the_controller_projects_the_goal(rendered):
    from iga_jax.deploy import geometry

    n = 0
    for sc, *_ in rendered:
        cam = _controller_camera(sc)
        for t in sc["tasks"]:
            if t.get("goal", {}).get("type") == "point":
                uv = geometry.project(cam.intrinsics, cam.T_base_camera, t["goal"]["point"])
                np.testing.assert_allclose(uv, t["goal"]["pixel"], atol=1e-4)
                n += 1
    assert n >= 1


def test_quat_yaw_turns_about_the_base_z_axis():
    from iga_jax.data.sim import scene

    for yaw in (-2.0, 0.0, 0.7, math.pi):
        c, s = math.cos(yaw), math.sin(yaw)
        np.testing.assert_allclose(scene.quat_matrix(scene.quat_yaw(yaw)), [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
