"""Dataset format v1: the validator names each problem, the importers round-trip, the reader
streams. No simulator needed: the datasets here are written by the importers from images drawn
in the test."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from iga_jax.data.dataset import Dataset, DatasetError, mask_boxes, mask_to_affordance
from iga_jax.data.importers import import_folder, import_labelme
from iga_jax.data.validate import validate
from tests.conftest import iga

H, W = 96, 128


def _scene_image(rng) -> np.ndarray:
    img = np.full((H, W, 3), 200, np.uint8)
    img += rng.integers(0, 20, img.shape, dtype=np.uint8)
    cv2.rectangle(img, (20, 30), (50, 70), (40, 40, 200), -1)  # mug body
    cv2.rectangle(img, (51, 40), (60, 60), (30, 30, 30), -1)  # mug handle
    cv2.rectangle(img, (75, 50), (115, 56), (180, 180, 180), -1)  # knife blade
    cv2.rectangle(img, (95, 48), (120, 58), (20, 60, 90), -1)
    return img


def _poly(x0, y0, x1, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def _labelme_folder(root: Path, n: int = 2) -> Path:
    src = root / "labelme"
    src.mkdir()
    rng = np.random.default_rng(0)
    instructions = []
    for i in range(n):
        cv2.imwrite(str(src / f"img{i}.png"), _scene_image(rng))
        shapes = [
            {"label": "mug/body", "points": _poly(20, 30, 50, 70), "shape_type": "polygon"},
            {"label": "mug/handle", "points": _poly(51, 40, 60, 60), "shape_type": "polygon"},
            {"label": "knife/blade", "points": _poly(75, 50, 94, 56), "shape_type": "polygon"},
            {"label": "knife/handle", "points": [[95, 48], [120, 58]], "shape_type": "rectangle"},
        ]
        (src / f"img{i}.json").write_text(json.dumps({"version": "5.4.1", "shapes": shapes, "imagePath": f"img{i}.png", "imageHeight": H, "imageWidth": W, "imageData": None}))
        instructions += [
            {"image": f"img{i}.png", "instruction": "pick up the mug with hot coffee", "action": "grasp", "target": "mug", "part": "handle"},
            {"image": f"img{i}.png", "instruction": "push the mug to the left", "action": "push", "target": "mug", "part": "body", "goal": "left"},
            {"image": f"img{i}.png", "instruction": "hand me the knife safely", "action": "grasp", "target": "knife", "part": "handle", "split": {"object": "seen", "instruction": "unseen"}},
        ]
    (src / "instructions.json").write_text(json.dumps(instructions))
    return src


@pytest.fixture()
def labelme_ds(tmp_path) -> Path:
    out = tmp_path / "ds"
    import_labelme(_labelme_folder(tmp_path), out)
    return out


def test_labelme_round_trip(labelme_ds):
    assert validate(labelme_ds) == []
    ds = Dataset(labelme_ds)
    assert ds.scene_ids() == ["img0", "img1"]
    sc = ds.scene("img0")
    mug = next(o for o in sc.objects if o.category == "mug")
    knife = next(o for o in sc.objects if o.category == "knife")
    handle = sc.load_mask(mug.id, "handle")
    want = np.zeros((H, W), np.uint8)
    cv2.fillPoly(want, [np.array(_poly(51, 40, 60, 60), np.int32)], 1)
    assert np.array_equal(handle, want > 0)
    assert np.array_equal(sc.load_mask(knife.id, "handle")[48:59, 95:121], np.ones((11, 26), bool))
    # the object mask is the union of its parts
    assert np.array_equal(sc.load_mask(mug.id), handle | sc.load_mask(mug.id, "body"))
    tasks = {t.instruction: t for t in sc.tasks}
    assert set(tasks) == {"pick up the mug with hot coffee", "push the mug to the left", "hand me the knife safely"}
    grasp, push = tasks["pick up the mug with hot coffee"], tasks["push the mug to the left"]
    assert grasp.target == mug.id and grasp.part == "handle" and grasp.action == "grasp"
    assert grasp.axis["image_angle_deg"] == pytest.approx(-90.0, abs=1e-6)  # the handle polygon is upright
    assert push.goal == {"type": "direction", "name": "left", "vector": [0.0, 1.0, 0.0]}
    assert tasks["hand me the knife safely"].instruction_split == "unseen"
    a = sc.load_affordance(grasp)
    assert abs(float(a.sum()) - 1) < 1e-5 and float(a[handle].sum()) > 0.999
    assert not (a > 0)[sc.load_mask(mug.id, "body")].any()  # the instruction picks the region
    assert "depth" in ds.meta["missing"] and "intrinsics" in ds.meta["missing"]
    samples = list(ds.samples())
    assert len(samples) == 6 and {s.sample_id for s in samples} >= {"img0/t00", "img1/t02"}


def test_folder_import_round_trip_with_camera_and_depth(tmp_path):
    src = tmp_path / "folder"
    src.mkdir()
    rng = np.random.default_rng(1)
    cv2.imwrite(str(src / "a.png"), _scene_image(rng))
    mask = np.zeros((H, W), np.uint8)
    mask[30:70, 20:61] = 255
    cv2.imwrite(str(src / "a_mug.png"), mask)
    handle = np.zeros((H, W), np.uint8)
    handle[40:60, 51:61] = 255
    cv2.imwrite(str(src / "a_handle.png"), handle)
    graded = np.zeros((H, W), np.uint16)
    graded[35:65, 25:45] = np.linspace(1000, 60000, 20, dtype=np.uint16)[None, :]
    cv2.imwrite(str(src / "a_push.png"), graded)
    cv2.imwrite(str(src / "a_depth.png"), np.full((H, W), 800, np.uint16))
    (src / "camera.json").write_text(json.dumps({"fx": 100.0, "fy": 100.0, "cx": 64.0, "cy": 48.0}))
    with open(src / "labels.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, ["image", "instruction", "action", "affordance", "object", "part", "mask", "depth", "goal"])
        wr.writeheader()
        wr.writerow({"image": "a.png", "instruction": "lift the mug by its handle", "action": "grasp", "affordance": "a_handle.png", "object": "mug", "part": "handle", "mask": "a_mug.png", "depth": "a_depth.png"})
        wr.writerow({"image": "a.png", "instruction": "push the mug toward the point", "action": "push", "affordance": "a_push.png", "object": "mug", "part": "body", "goal": "100,20"})
    out = tmp_path / "ds"
    res = import_folder(src, out)
    assert res["tasks"] == 2 and "depth" not in res["missing"] and "intrinsics" not in res["missing"] and "extrinsics" in res["missing"]
    assert validate(out) == []
    sc = Dataset(out).scene("a")
    assert sc.camera.fx == 100.0 and sc.load_depth()[0, 0] == pytest.approx(0.8)
    t0, t1 = sc.tasks
    # a binary mask becomes the smoothed map of the dataset rule; a graded map is kept as drawn
    assert np.allclose(sc.load_affordance(t0), mask_to_affordance(handle > 0), atol=2e-5)
    g = graded.astype(np.float64)
    assert np.allclose(sc.load_affordance(t1), g / g.sum(), atol=1e-6)
    assert t1.goal == {"type": "pixel", "pixel": [100.0, 20.0]}
    assert np.array_equal(sc.load_mask(1), mask > 0)


def test_camera_model_only_with_intrinsics(labelme_ds, tmp_path):
    """A LabelMe import has no intrinsics: dataset.json names no camera model, and still validates.
    With a camera.json beside the images, the same import says `pinhole`."""
    assert "camera_model" not in json.loads((labelme_ds / "dataset.json").read_text())
    assert validate(labelme_ds) == []
    (tmp_path / "with_k").mkdir()
    src = _labelme_folder(tmp_path / "with_k")
    (src / "camera.json").write_text(json.dumps({"fx": 100.0, "fy": 100.0, "cx": 64.0, "cy": 48.0}))
    import_labelme(src, tmp_path / "ds_k")
    assert json.loads((tmp_path / "ds_k" / "dataset.json").read_text())["camera_model"] == "pinhole"
    assert validate(tmp_path / "ds_k") == []


def _break(ds: Path, tmp_path: Path, name: str) -> Path:
    out = tmp_path / name
    shutil.copytree(ds, out)
    return out


def test_validate_names_each_problem(labelme_ds, tmp_path):
    d = labelme_ds / "scenes" / "img0"
    scene = json.loads((d / "scene.json").read_text())
    mug = next(o for o in scene["objects"] if o["category"] == "mug")

    missing = _break(labelme_ds, tmp_path, "missing")
    (missing / "scenes/img0" / mug["parts"]["handle"]).unlink()
    (p,) = validate(missing)
    assert "img0/mask_1_handle.png" in p and "objects[0].parts.handle" in p and "missing" in p

    size = _break(labelme_ds, tmp_path, "size")
    cv2.imwrite(str(size / "scenes/img0" / mug["mask"]), np.full((H // 2, W), 255, np.uint8))
    (p,) = validate(size)
    assert "img0/mask_1.png" in p and "objects[0].mask" in p and "128x48" in p and "128x96" in p

    target = _break(labelme_ds, tmp_path, "target")
    s = json.loads((target / "scenes/img1/scene.json").read_text())
    s["tasks"][1]["target"] = 99
    (target / "scenes/img1/scene.json").write_text(json.dumps(s))
    (p,) = validate(target)
    assert "img1/scene.json" in p and "tasks[1].target" in p and "unknown object id 99" in p

    empty = _break(labelme_ds, tmp_path, "empty")
    cv2.imwrite(str(empty / "scenes/img0/affordance_t02.png"), np.zeros((H, W), np.uint16))
    (p,) = validate(empty)
    assert "affordance_t02.png" in p and "tasks[2].affordance" in p and "empty" in p

    schema = _break(labelme_ds, tmp_path, "schema")
    s = json.loads((schema / "scenes/img0/scene.json").read_text())
    s["tasks"][0]["action"] = "throw"
    del s["tasks"][1]["goal"]
    (schema / "scenes/img0/scene.json").write_text(json.dumps(s))
    probs = validate(schema)
    assert any("tasks[0].action" in p and "throw" in p for p in probs)
    assert any("tasks[1]" in p and "goal" in p for p in probs)  # a push needs a goal


def test_cli_validate_and_import(labelme_ds, tmp_path):
    r = iga("data", "validate", str(labelme_ds))
    assert r.returncode == 0 and "ok:" in r.stdout and "6 tasks" in r.stdout
    bad = _break(labelme_ds, tmp_path, "bad")
    (bad / "scenes/img1/rgb.png").unlink()
    r = iga("data", "validate", str(bad))
    assert r.returncode == 16
    assert "img1/rgb.png: rgb: file missing" in r.stderr and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("iga data: error:")
    (tmp_path / "x").mkdir()
    src = _labelme_folder(tmp_path / "x")
    r = iga("data", "import", "--format", "labelme", str(src), "--out", str(tmp_path / "imported"))
    assert r.returncode == 0, r.stderr
    assert "missing depth" in r.stdout and "missing intrinsics" in r.stdout
    r = iga("data", "import", "--format", "labelme", str(src), "--out", str(tmp_path / "imported"))
    assert r.returncode == 16 and "--overwrite" in r.stderr


def test_importer_errors_name_the_file(tmp_path):
    src = _labelme_folder(tmp_path)
    ins = json.loads((src / "instructions.json").read_text())
    ins[0]["part"] = "spout"
    (src / "instructions.json").write_text(json.dumps(ins))
    with pytest.raises(DatasetError, match=r"img0 instructions\[0\]: part: object 'mug' has no part 'spout'"):
        import_labelme(src, tmp_path / "o1")
    with pytest.raises(DatasetError, match="no labels.csv or labels.json"):
        import_folder(src, tmp_path / "o2")


def test_dataset_reader_refuses_foreign_formats(tmp_path):
    (tmp_path / "dataset.json").write_text(json.dumps({"format": "coco", "version": 1}))
    with pytest.raises(DatasetError, match="format: expected 'iga-dataset', found 'coco'"):
        Dataset(tmp_path)


def test_affordance_rule_and_boxes():
    m = np.zeros((40, 60), bool)
    m[10:20, 5:45] = True
    a = mask_to_affordance(m)
    assert abs(a.sum() - 1) < 1e-6 and not a[~m].any()
    assert np.unravel_index(a.argmax(), a.shape)[1] in range(20, 30)  # peaks in the middle of the part
    bbox, obb = mask_boxes(m)
    assert bbox == [5, 10, 45, 20]
    assert obb["size"][0] > obb["size"][1] and abs(obb["angle_deg"]) < 1e-6


def test_intent_is_carried_beside_the_primitive(tmp_path):
    """A real affordance label (here `pound`) is kept as the task's intent; `action` stays the primitive."""
    src = _labelme_folder(tmp_path)
    rows = json.loads((src / "instructions.json").read_text())
    rows[0]["intent"] = "pound"
    (src / "instructions.json").write_text(json.dumps(rows))
    import_labelme(src, tmp_path / "ds")
    assert validate(tmp_path / "ds") == []
    tasks = Dataset(tmp_path / "ds").scene("img0").tasks
    assert (tasks[0].action, tasks[0].intent) == ("grasp", "pound") and tasks[1].intent is None
