"""`iga data synth --appearance strong`: reproducible, a different look, the same labels pixel for pixel."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from tests.conftest import iga

pytest.importorskip("pybullet")

from iga_jax.data.sim import scene as S  # noqa: E402


def _gen(seed, index, appearance, split="train", unseen=False):
    cfg = S.SceneConfig(width=160, height=120, appearance=appearance)
    return S.generate("s", split, np.random.default_rng([seed, index]), cfg, unseen_objects=unseen, unseen_instructions=unseen)


def _decode(png: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)


@pytest.mark.parametrize(("index", "split", "unseen"), [(0, "train", False), (3, "test", None)])
def test_labels_identical_and_look_different(index, split, unseen):
    sc_d, im_d, spec_d = _gen(0, index, "default", split, unseen)
    sc_s, im_s, spec_s = _gen(0, index, "strong", split, unseen)
    # Labels: the same files, byte for byte (object and part masks, affordance maps, depth), the same
    # objects, boxes, parts, tasks and axes; only rgb.png differs.
    assert sorted(im_d) == sorted(im_s) and any(k.startswith("affordance_") for k in im_d) and any(k.count("_") == 2 for k in im_d)
    for k in im_d:
        if k != "rgb.png":
            assert im_d[k] == im_s[k], k
    assert sc_d == sc_s
    assert [b["position"] for b in spec_d["bodies"]] == [b["position"] for b in spec_s["bodies"]]
    a, b = _decode(im_d["rgb.png"]).astype(int), _decode(im_s["rgb.png"]).astype(int)
    assert np.abs(a - b).mean() > 10  # a different picture, not a tint


def test_same_seed_same_scene_and_the_reload_renders_it():
    _, im1, spec1 = _gen(1, 2, "strong")
    _, im2, spec2 = _gen(1, 2, "strong")
    assert im1["rgb.png"] == im2["rgb.png"] and json.dumps(spec1, sort_keys=True) == json.dumps(spec2, sort_keys=True)
    _, im_other, _ = _gen(1, 3, "strong")
    assert im_other["rgb.png"] != im1["rgb.png"]
    # The closed loop acts on the reloaded scene: it must look like the stored image.
    live = S.reload_scene(json.loads(json.dumps(spec1)))
    try:
        rgb = live.render()[0]
    finally:
        live.close()
    assert np.array_equal(rgb, cv2.cvtColor(_decode(im1["rgb.png"]), cv2.COLOR_BGR2RGB))


def _physics(urdf: str) -> str:
    return re.sub(r"<material .*?</material>", "", urdf)


def test_what_strong_changes():
    parts_differ, textured_parts, borrowed = 0, 0, 0
    for index in range(6):
        _, _, d = _gen(2, index, "default")
        _, _, s = _gen(2, index, "strong")
        assert "table_surface" not in d and "background" not in d and not any("rgba" in b for b in d["bodies"])
        labelled = [b for b in s["bodies"] if not b.get("distractor")]
        looks = {tuple(c[:3]) for b in labelled for c in b["colours"].values()}
        for bd, bs in zip(d["bodies"], s["bodies"], strict=True):
            # Only the visual materials change: shapes, masses and inertias are the default's text.
            if "urdf" in bd:
                assert _physics(bd["urdf"]) == _physics(bs["urdf"])
            if bs.get("distractor"):
                assert tuple(bs["rgba"]["-1"][:3]) in looks  # a distractor wears a target's colour
                continue
            cols = list(bs["colours"].values())
            parts_differ += any(c != cols[0] for c in cols[1:])
            textured_parts += any(link != "-1" for link in bs["textures"])
            others = {tuple(c) for o in labelled if o is not bs for c in o["colours"].values()}
            borrowed += any(tuple(c) in others for c in cols)
            # The URDF carries the part colours it was recoloured to (each primitive's shade kept).
            for part, c in bs["colours"].items():
                for m in re.finditer(rf'<material name="{re.escape(part)}_\d+"><color rgba="([^"]+)"', bs["urdf"]):
                    rgba = np.array([float(x) for x in m.group(1).split()])
                    if tuple(rgba) == (0.12, 0.1, 0.09, 1.0):  # a container's dark opening stays dark
                        continue
                    k = int(np.argmax(c))
                    assert np.allclose(rgba[:3], np.minimum(1.0, np.asarray(c) * rgba[k] / c[k]), atol=2e-3), (part, c, rgba)
        assert s["table_surface"]["patches"] and s["table"]["textures"] == {}
    assert parts_differ >= 10 and textured_parts >= 3 and borrowed >= 2


def test_surface_picture_follows_the_table():
    # The table picture is painted in table coordinates: the same table point keeps its texel when
    # the camera moves, so two views of one scene agree where they both see the same spot.
    _, im, spec = _gen(0, 1, "strong")
    desc = dict(spec["table_surface"], patches=[{"kind": "plain", "seed": 1, "colour": [1.0, 0.0, 0.0], "shape": "rect",
                                                   "center": [0.5, 0.5], "size": [0.05, 0.05], "angle": 0.0}])
    desc["colour"] = [0.0, 0.0, 1.0]
    spec = dict(spec, bodies=[], table_surface=desc)
    live = S.build(spec)
    try:
        rgb, depth, seg = live.render()
        cam = live.camera()
    finally:
        live.close()
    red = (rgb[..., 0] > 2 * rgb[..., 2]) & (seg >= 0)
    assert red.sum() > 20
    v, u = np.nonzero(red)
    z = depth[v, u]
    pc = np.stack([(u - cam["cx"]) / cam["fx"] * z, (v - cam["cy"]) / cam["fy"] * z, z, np.ones_like(z)])
    xy = (np.asarray(cam["cam_to_base"]) @ pc)[:2]
    # The patch is 5% of the 1.6 x 1.4 m top, centred on the table's centre (0.5, 0).
    assert np.all(np.abs(xy[0] - S.TABLE_CENTER[0]) < 0.05) and np.all(np.abs(xy[1] - S.TABLE_CENTER[1]) < 0.045)


def test_cli_flag(tmp_path):
    r = iga("data", "synth", "--help")
    assert r.returncode == 0 and "--appearance" in r.stdout and "pixel for pixel" in r.stdout
    r = iga("data", "synth", "--eval-scenes", "--appearance", "strong", "--out", str(tmp_path / "e"), timeout=120)
    assert r.returncode != 0 and "--appearance" in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    out = tmp_path / "d"
    r = iga("data", "synth", "--appearance", "strong", "--out", str(out), "--scenes", "2", "--size", "160x120", "--workers", "1", timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "synth.json").read_text())["appearance"] == "strong"  # a rerun without the flag is another dataset
    sc = json.loads((out / "scenes" / "000000" / "scene.json").read_text())
    assert sc["source"]["appearance"] == "strong"
    assert "table_surface" in json.loads((out / "scenes" / "000000" / "sim.json").read_text())
    r = iga("data", "validate", str(out))
    assert r.returncode == 0, r.stderr
    # Two worker processes draw the same scenes byte for byte (the appearance generator is the
    # scene's, not the process's).
    out2 = tmp_path / "d2"
    r = iga("data", "synth", "--appearance", "strong", "--out", str(out2), "--scenes", "2", "--size", "160x120", "--workers", "2", timeout=300)
    assert r.returncode == 0, r.stderr
    for sid in ("000000", "000001"):
        assert (out / "scenes" / sid / "rgb.png").read_bytes() == (out2 / "scenes" / sid / "rgb.png").read_bytes()
