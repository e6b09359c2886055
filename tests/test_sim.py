"""The PyBullet scene generator: determinism, exact part labels, instruction-dependent maps,
held-out splits, the six evaluation scenes and exact reloads. Small images (160x120) keep it fast."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from iga_jax.data.dataset import Dataset  # noqa: E402
from iga_jax.data.sim import grammar, objects, scene, synth  # noqa: E402
from iga_jax.data.validate import validate  # noqa: E402

W, H = 160, 120


def _digest(root: Path) -> dict[str, str]:
    return {str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(root.rglob("*")) if f.is_file()}


@pytest.fixture(scope="module")
def ds_dir(tmp_path_factory) -> Path:
    # Half the scenes are test scenes, so held-out models and phrasings occur too.
    out = tmp_path_factory.mktemp("synth") / "ds"
    synth.synthesize(out, scenes=24, seed=0, workers=1, width=W, height=H, test_frac=0.5)
    return out


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "ds"
    synth.synthesize(out, scenes=0, eval_scenes=True, tasks=8, width=W, height=H)
    return out


def test_model_table_meets_the_spec():
    assert len(objects.MODELS) >= 30
    assert len(objects.CATEGORIES) >= 10
    for m in objects.MODELS.values():
        assert len(m.part_names) >= 2, m.name
        # every part an intent refers to exists on every model of the category
        for part in grammar.CATEGORY_INTENTS[m.category].values():
            assert part in m.part_names, (m.name, part)
        urdf = objects.build_urdf(m.name, objects.lift(m.parts()), {p: (0.5, 0.5, 0.5) for p in m.part_names})
        for p in m.part_names:
            assert f'<link name="{p}">' in urdf
    assert {m.category for m in objects.models(unseen=True)} >= {"teapot", "ladle"}
    assert not {m.category for m in objects.models(unseen=False)} & {"teapot", "ladle"}


def test_dataset_is_valid_and_readable(ds_dir):
    assert validate(ds_dir) == []
    ds = Dataset(ds_dir)
    s = next(ds.samples())
    assert s.rgb.shape == (H, W, 3) and s.rgb.dtype == np.uint8
    assert s.affordance.shape == (H, W) and abs(float(s.affordance.sum()) - 1) < 1e-5
    assert s.region.dtype == bool and s.region.any()
    sc = ds.scene(s.scene_id)
    depth = sc.load_depth()
    assert depth.shape == (H, W) and 0.3 < float(np.median(depth[depth > 0])) < 1.5  # metres, camera ~0.8 m away


def test_same_seed_same_bytes_with_one_and_two_workers(tmp_path):
    a, b = tmp_path / "w1", tmp_path / "w2"
    synth.synthesize(a, scenes=5, seed=7, workers=1, width=W, height=H)
    synth.synthesize(b, scenes=5, seed=7, workers=2, width=W, height=H)
    da, db = _digest(a), _digest(b)
    da.pop("synth.json"), db.pop("synth.json")
    assert da == db and len(da) > 5 * 8
    c = tmp_path / "other-seed"
    synth.synthesize(c, scenes=5, seed=8, workers=1, width=W, height=H)
    assert _digest(c)["scenes/000000/rgb.png"] != da["scenes/000000/rgb.png"]


def test_resume_skips_finished_scenes_and_refuses_other_arguments(tmp_path):
    out = tmp_path / "ds"
    synth.synthesize(out, scenes=3, seed=1, workers=1, width=W, height=H)
    before = _digest(out)
    import shutil

    shutil.rmtree(out / "scenes" / "000001")  # as if killed before this scene was renamed into place
    res = synth.synthesize(out, scenes=3, seed=1, workers=1, width=W, height=H)
    assert res["written"] == 1 and res["skipped"] == 2
    assert _digest(out) == before
    from iga_jax.data.dataset import DatasetError

    with pytest.raises(DatasetError, match="other arguments"):
        synth.synthesize(out, scenes=3, seed=2, workers=1, width=W, height=H)


def test_part_masks_agree_with_segmentation_and_ray_casts(ds_dir):
    ds = Dataset(ds_dir)
    hits = total = 0
    for sc in list(ds.scenes())[:6]:
        live = scene.reload_scene(sc.load_sim())
        try:
            _, _, seg = live.render()
            obj, link = scene.decode_seg(seg)
            cam = sc.camera
            origin = cam.cam_to_base[:3, 3]
            rays_from, rays_to, expect = [], [], []
            rng = np.random.default_rng(0)
            for o in sc.objects:
                uid = live.bodies[o.id]
                for part, link_idx in live.links[o.id].items():
                    if part not in o.part_paths:
                        continue
                    m = sc.load_mask(o.id, part)
                    # exact: the stored part mask is the (object, link) segmentation
                    assert np.array_equal(m, (obj == uid) & (link == link_idx)), (sc.id, o.name, part)
                    ys, xs = np.nonzero(m)
                    for k in rng.choice(len(xs), size=min(10, len(xs)), replace=False):
                        d = np.linalg.solve(cam.K, [xs[k], ys[k], 1.0])
                        rays_from.append(origin)
                        rays_to.append(origin + 3.0 * cam.cam_to_base[:3, :3] @ (d / np.linalg.norm(d)))
                        expect.append((uid, link_idx))
            for r, e in zip(live.p.rayTestBatch(rays_from, rays_to), expect, strict=True):
                total += 1
                hits += (r[0], r[1]) == e
        finally:
            live.close()
    # independent geometry: a ray through the pixel (intrinsics + extrinsics) hits that very part
    assert total > 100 and hits / total >= 0.95, (hits, total)


def test_affordance_mass_lies_on_the_instructed_part(ds_dir):
    ds = Dataset(ds_dir)
    n = 0
    for sc in ds.scenes():
        for t in sc.tasks:
            a = sc.load_affordance(t)
            part = sc.load_mask(t.target, t.part)
            assert float(a[part].sum()) >= 0.95, (sc.id, t.id)
            n += 1
            if t.action == "grasp":
                assert -90 <= t.axis["image_angle_deg"] < 90 and abs(np.linalg.norm(t.axis["base_vector"]) - 1) < 1e-6
            else:
                assert t.goal["type"] in ("direction", "point")
    assert n > 50


def test_same_object_two_instructions_give_disjoint_maps_in_every_category(ds_dir):
    ds = Dataset(ds_dir)
    covered = set()
    for sc in ds.scenes():
        for o in sc.objects:
            maps = [(t.part, sc.load_affordance(t) > 0) for t in sc.tasks if t.target == o.id]
            if any(p1 != p2 and not (m1 & m2).any() for i, (p1, m1) in enumerate(maps) for p2, m2 in maps[i + 1 :]):
                covered.add(o.category)
    two_part = {c for c, intents in grammar.CATEGORY_INTENTS.items() if len(set(intents.values())) >= 2}
    assert two_part == covered, two_part - covered


def test_unseen_split_shares_no_instruction_and_no_model_with_training(ds_dir, eval_dir):
    assert not grammar.all_phrasings(True) & grammar.all_phrasings(False)
    ds = Dataset(ds_dir)
    train_instr, train_models = set(), set()
    for sc in ds.scenes("train"):
        train_models |= {o.model for o in sc.objects if o.category in objects.CATEGORIES}
        train_instr |= {t.instruction for t in sc.tasks}
        assert all(t.object_split == "seen" and t.instruction_split == "seen" for t in sc.tasks)
    unseen_instr, unseen_models = set(), set()
    for d in (ds, Dataset(eval_dir)):
        for sc in d.scenes():
            unseen_instr |= {t.instruction for t in sc.tasks if t.instruction_split == "unseen"}
            unseen_models |= {sc.object(t.target).model for t in sc.tasks if t.object_split == "unseen"}
    assert unseen_instr and unseen_models
    assert not unseen_instr & train_instr
    assert not unseen_models & train_models


def test_six_evaluation_scenes(eval_dir):
    ds = Dataset(eval_dir)
    assert validate(eval_dir) == []
    ids = ds.scene_ids()
    assert ids == [f"eval-{k}" for k in range(1, 7)]
    for k, sc in enumerate(ds.scenes(), start=1):
        assert len(sc.tasks) == 8
        want = "unseen" if k >= 4 else "seen"
        assert {t.object_split for t in sc.tasks} == {want} and {t.instruction_split for t in sc.tasks} == {want}
        assert sc.raw["source"]["seed"] == synth.EVAL_SEEDS[k]


def test_reloaded_scene_renders_the_stored_image_and_is_live(ds_dir, eval_dir):
    for d in (ds_dir, eval_dir):
        for sc in list(Dataset(d).scenes())[:3]:
            live = scene.reload_scene(sc.sim_path)
            try:
                rgb, depth, _ = live.render()
                assert np.abs(rgb.astype(int) - sc.load_rgb()).mean() <= 1.0
                stored = sc.load_depth()
                assert np.abs(depth - stored)[stored > 0].max() < 0.002
                # the live client steps physics; a resting object stays put
                inst = sc.objects[0].id
                p0, _ = live.pose(inst)
                for _ in range(60):
                    live.p.stepSimulation()
                assert np.linalg.norm(np.subtract(live.pose(inst)[0], p0)) < 0.01
            finally:
                live.close()


def test_intrinsics_deproject_the_table_to_z_zero(ds_dir):
    sc = next(Dataset(ds_dir).scenes())
    depth = sc.load_depth()
    table = np.ones_like(depth, bool)
    for o in sc.objects:
        table &= ~sc.load_mask(o.id)
    table &= depth > 0
    ys, xs = np.nonzero(table)
    z = depth[ys, xs]
    pc = np.linalg.solve(sc.camera.K, np.stack([xs, ys, np.ones_like(xs)]).astype(float)) * z
    pb = sc.camera.cam_to_base[:3, :3] @ pc + sc.camera.cam_to_base[:3, 3:4]
    assert abs(float(np.median(pb[2]))) < 0.003  # table top at z = 0 (mm depth quantisation, 1-px offsets)


def test_sim_json_is_self_contained(ds_dir):
    spec = json.loads((ds_dir / "scenes" / "000000" / "sim.json").read_text())
    assert spec["version"] == scene.SPEC_VERSION
    for b in spec["bodies"]:
        assert ("urdf" in b) or ("file" in b and "global_scaling" in b)
        assert len(b["position"]) == 3 and len(b["orientation"]) == 4
    assert {"eye", "target", "up", "fov_deg", "width", "height"} <= set(spec["camera"])
    assert {"direction", "color", "distance", "ambient", "diffuse", "specular"} <= set(spec["light"])


def test_cli_synth_validate_show(tmp_path):
    from tests.conftest import iga

    out = tmp_path / "ds"
    r = iga("data", "synth", "--out", str(out), "--scenes", "2", "--seed", "3", "--size", "160x120", "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert "wrote 2 scenes" in r.stdout
    r = iga("data", "validate", str(out))
    assert r.returncode == 0 and "2 scenes" in r.stdout
    r = iga("data", "show", str(out), "--out", str(tmp_path / "sheets"))
    assert r.returncode == 0, r.stderr
    import cv2

    sheet = cv2.imread(str(tmp_path / "sheets" / "000000.png"))
    n_tasks = len(json.loads((out / "scenes/000000/scene.json").read_text())["tasks"])
    rows = -(-(n_tasks + 1) // 4)
    assert sheet.shape == (rows * 240, 4 * 320, 3)
    r = iga("data", "synth", "--out", str(out), "--scenes", "2", "--size", "12x3")
    assert r.returncode != 0 and "--size" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
def test_killed_synth_resumes_to_the_same_bytes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.conftest import ROOT

    ref, out = tmp_path / "ref", tmp_path / "killed"
    args = ["--scenes", "16", "--seed", "4", "--size", "160x120", "--workers", "2"]
    cmd = [sys.executable, "-m", "iga_jax.cli", "data", "synth", "--out"]
    proc = subprocess.Popen([*cmd, str(out), *args], cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "scenes").glob("0*"))) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the workers too, mid-scene
    proc.wait()
    assert not (out / "dataset.json").exists()
    done = len(list((out / "scenes").glob("0*")))
    assert 3 <= done < 16
    r = subprocess.run([*cmd, str(out), *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"({done} already there)" in r.stdout
    synth.synthesize(ref, scenes=16, seed=4, workers=1, width=W, height=H)
    assert _digest(out) == _digest(ref)


def test_eval_scene_in_memory_matches_the_written_one(eval_dir):
    from iga_jax.data.sim import eval_scene

    sc, images, spec = eval_scene(5, tasks=8, width=W, height=H)
    stored = eval_dir / "scenes" / "eval-5"
    assert images["rgb.png"] == (stored / "rgb.png").read_bytes()
    assert sc["tasks"] == json.loads((stored / "scene.json").read_text())["tasks"]
    assert spec == json.loads((stored / "sim.json").read_text())


def test_every_grasp_part_of_every_model_fits_the_default_stroke_but_a_squat_bottles_body():
    # At the extremes of the scale jitter and at any yaw, each part a grasp instruction names has a
    # piece an 85 mm gripper closes on (a box lid by its knob or bar, not across the 10-19 cm lid),
    # except the squat bottle's body: 7.8-9.9 cm wide, and its 4 cm neck is under the 4.8 cm cap.
    from iga_jax.deploy import geometry
    from iga_jax.gripper import Gripper

    assert scene.GRASP_MIN_MARGIN_M == min(geometry.GRASP_MARGINS_M)  # one margin, the controller's
    stroke = Gripper().stroke_m
    for m in objects.MODELS.values():
        for intent, part in grammar.CATEGORY_INTENTS[m.category].items():
            if grammar.INTENTS[intent].action != "grasp":
                continue
            for s in (1 - scene.SceneConfig().scale_jitter, 1 + scene.SceneConfig().scale_jitter):
                for yaw in (0.0, 0.7, 2.0):
                    b = {"model": m.name, "scale": s, "orientation": [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]}
                    # A 7 cm water bottle at +12% is 7.8 cm: with 4 mm a side, more than 8.5 cm.
                    too_wide = (m.name, part) == ("bottle_squat", "body") or ((m.name, part) == ("bottle_water", "body") and s > 1.1)
                    assert scene.part_fits_stroke(b, part, stroke) != too_wide, (m.name, part, s, yaw)
    upright = [0.0, 0.0, 0.0, 1.0]
    assert scene.narrowest_piece_m({"model": "box_cube", "scale": 1.0, "orientation": upright}, "lid") == pytest.approx(2 * objects.LID_KNOB_RADIUS_M, rel=0.03)
    # The squat bottle's widest-stroke check sees the body, not the covered neck: 9 cm.
    assert scene.narrowest_piece_m({"model": "bottle_squat", "scale": 1.0, "orientation": upright}, "body") == pytest.approx(0.09, rel=0.03)


def test_generator_writes_no_grasp_task_no_gripper_of_the_stroke_could_do(monkeypatch):
    # A lid with nothing on it (the old box model: 9.6-13 cm wide) is wider than the 85 mm stroke:
    # "open the box" on it is a task no method can do, so the generator draws other tasks instead.
    def plain_box(w=0.12, d=0.09, h=0.07, lid_h=0.018, **_):
        return [("body", [objects._box(w, d, h, z=h / 2)]), ("lid", [objects._box(w + 0.006, d + 0.006, lid_h, z=h + lid_h / 2 - 0.004)])]

    b = {"model": "box_cube", "scale": 1.0, "orientation": [0.0, 0.0, 0.0, 1.0]}
    assert scene.part_fits_stroke(b, "lid", 0.085)
    monkeypatch.setitem(objects.BUILDERS, "box", plain_box)
    assert not scene.part_fits_stroke(b, "lid", 0.085)
    assert scene.part_fits_stroke(b, "lid", 0.12)  # a wider gripper could
    seen_box = 0
    for k in range(12):
        sc, _, _ = scene.generate(f"s{k}", "test", np.random.default_rng([5, k]), scene.SceneConfig(width=W, height=H, targets=(5, 6)), n_tasks=20)
        cats = {o["id"]: o["category"] for o in sc["objects"]}
        seen_box += "box" in cats.values()
        assert not [t for t in sc["tasks"] if cats[t["target"]] == "box" and t["part"] == "lid"], k
        assert len(sc["tasks"]) == 20  # the 20 tasks are drawn from the possible ones
    assert seen_box >= 2
    # A gripper whose stroke fits the plain lid gets lid tasks again, on the same scenes.
    wide = 0
    for k in range(12):
        sc, _, _ = scene.generate(f"s{k}", "test", np.random.default_rng([5, k]), scene.SceneConfig(width=W, height=H, targets=(5, 6), grasp_stroke_m=0.14), n_tasks=20)
        wide += sum(t["part"] == "lid" for t in sc["tasks"])
    assert wide > 0
