"""Augmentation: rotations keep labels exact, restyles never change a labeled pixel,
paraphrases never reach the unseen split, provenance, determinism and resume after SIGKILL.
Scenes are small PyBullet renders (160x120) so the whole file runs in well under a minute."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from iga_jax.data.augment import Options, augment  # noqa: E402
from iga_jax.data.augment import paraphrase as para_lib  # noqa: E402
from iga_jax.data.augment import rotate as rot  # noqa: E402
from iga_jax.data.augment.pipeline import load_arrays  # noqa: E402
from iga_jax.data.augment.restyle import style_from_prompt  # noqa: E402
from iga_jax.data.dataset import Dataset, mask_axis, mask_boxes  # noqa: E402
from iga_jax.data.sim import grammar, synth  # noqa: E402
from iga_jax.data.validate import validate  # noqa: E402
from tests.conftest import ROOT, iga  # noqa: E402

W, H = 160, 120


def _digest(root: Path) -> dict[str, str]:
    return {str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(root.rglob("*")) if f.is_file()}


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    """4 train scenes and 2 test scenes (the test scenes carry unseen-split instructions)."""
    out = tmp_path_factory.mktemp("src") / "ds"
    synth.synthesize(out, scenes=6, seed=3, workers=1, width=W, height=H, val_frac=0.0, test_frac=0.34)
    return out


@pytest.fixture(scope="module")
def augmented(src, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("aug") / "ds"
    r = iga("data", "augment", "--in", str(src), "--out", str(out), "--rotations", "2", "--restyle", "2", "--paraphrases", "2", "--workers", "2", "--seed", "5")
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout
    return out


def _peak(a: np.ndarray) -> np.ndarray:
    """(row, col) of the map's peak: the weighted centre of the pixels above half the maximum,
    so a ridge (a handle's map is flat along its middle) has one well-defined peak."""
    top = a >= 0.5 * a.max()
    ys, xs = np.nonzero(top)
    w = a[top]
    return np.array([(ys * w).sum() / w.sum(), (xs * w).sum() / w.sum()])


# ---------------------------------------------------------------- rotation


@pytest.mark.parametrize("theta", [23.0, 90.0, -137.0])
def test_rotation_round_trip_recovers_the_peak_and_keeps_mass_on_the_part(src, theta):
    ds = Dataset(src)
    checked, wrong = 0, []
    for sc in ds.scenes("train"):
        arr = load_arrays(sc)
        for t in sc.tasks:
            part = arr.parts[t.target][t.part]
            a = arr.maps[t.id]
            c, _ = mask_axis(arr.masks[t.target])
            A, B = rot.rotation_about(c, theta), rot.rotation_about(c, -theta)
            a1, m1 = rot.warp_map(a, A, part), rot.warp_mask(part, A)
            if a1.sum() < 0.98 * a.sum():  # rotated partly out of the image: not this test's case
                continue
            assert a1[m1].sum() / a1.sum() >= 0.95, (sc.id, t.id)
            wrong.append(a1[rot.warp_mask(part, B)].sum() / a1.sum())  # the mask turned the other way
            back = rot.warp_map(a1, B)
            assert np.abs(_peak(back) - _peak(a)).max() <= 1.0, (sc.id, t.id, _peak(back), _peak(a))
            # and the peak moved where the transform sends it
            p = rot.transform_point(A, _peak(a)[::-1])
            assert np.hypot(*(np.array(p) - _peak(a1)[::-1])) <= 2.0, (sc.id, t.id)
            checked += 1
    assert checked >= 10
    assert np.mean(wrong) < 0.8  # the check above would catch a map and mask warped differently


def test_rotated_scenes_have_exactly_warped_labels(src, augmented):
    ds, out = Dataset(src), Dataset(augmented)
    rotated = [s for s in out.scene_ids("train") if "-r" in s]
    assert len(rotated) >= 6
    for sid in rotated:
        sc = out.scene(sid)
        prov = sc.raw["source"]
        op = prov["ops"][0]
        assert prov["generator"] == "iga data augment" and prov["backend"]["backend"] == "opencv" and op["op"] == "rotate_object"
        assert prov["two_d_only"] is False and "sim" not in sc.raw and sc.camera.K is not None
        orig = ds.scene(prov["from"])
        A = rot.rotation_about(op["center"], op["angle_deg"])
        obj = op["object"]
        for o in orig.objects:
            m_new = sc.load_mask(o.id)
            if o.id == obj:
                assert np.array_equal(m_new, rot.warp_mask(orig.load_mask(o.id), A))
                for p in o.part_paths:
                    assert np.array_equal(sc.load_mask(o.id, p), rot.warp_mask(orig.load_mask(o.id, p), A) & m_new)
                bbox, obb = mask_boxes(m_new)
                assert sc.object(o.id).bbox == bbox and sc.object(o.id).obb == obb and "aabb_base" not in sc.object(o.id).raw
            else:  # every other object untouched, pixels and labels
                assert np.array_equal(m_new, orig.load_mask(o.id))
                assert np.array_equal(sc.load_rgb()[m_new], orig.load_rgb()[m_new])
        for t, t0 in zip(sc.tasks, orig.tasks, strict=True):
            a = sc.load_affordance(t)
            assert a[~sc.load_region(t)].sum() == 0  # all mass on the (rotated) part
            if t.target != obj:
                assert np.array_equal(a, orig.load_affordance(t0))
                continue
            expect = rot.restrict_map(rot.warp_map(orig.load_affordance(t0), A, orig.load_region(t0)), sc.load_region(t))
            assert np.abs(a / a.max() - expect / expect.max()).max() <= 1.0 / 65535 + 1e-6  # equal up to the 16-bit PNG
            if t.action == "grasp" and t.axis:
                assert "base_vector" not in t.axis
                # an elongated part's axis turns with the image (PCA on pixels: a few degrees of slack)
                _, ev = np.linalg.eigh(np.cov(np.stack(np.nonzero(orig.load_region(t0)))))
                w = np.linalg.eigvalsh(np.cov(np.stack(np.nonzero(orig.load_region(t0)))))
                if w[1] > 6 * w[0]:
                    d = (t.axis["image_angle_deg"] - rot.rotate_axis_angle(t0.axis["image_angle_deg"], op["angle_deg"]) + 90) % 180 - 90
                    assert abs(d) < 6, (sid, t.id, d)


def test_image_rotation_is_marked_2d_only(src, tmp_path):
    out = tmp_path / "img"
    res = augment(src, out, Options(rotations=1, rotation_mode="image", seed=1))
    assert validate(out) == [] and res["counts"]["rotations"] >= 3
    ds = Dataset(out)
    for sid in [s for s in ds.scene_ids() if s.endswith("-r0")]:
        sc = ds.scene(sid)
        assert sc.raw["source"]["two_d_only"] is True and sc.raw["source"]["ops"][0]["op"] == "rotate_image"
        assert sc.camera.K is None and sc.camera.cam_to_base is None
        for t in sc.tasks:
            assert sc.load_affordance(t)[~sc.load_region(t)].sum() == 0


# ---------------------------------------------------------------- restyle


def test_restyle_never_changes_a_labeled_pixel_and_changes_the_background(src, augmented):
    ds, out = Dataset(src), Dataset(augmented)
    restyled = [s for s in out.scene_ids("train") if "-s" in s]
    assert len(restyled) == 8
    prompts = set()
    for sid in restyled:
        sc = out.scene(sid)
        prov = sc.raw["source"]
        orig = ds.scene(prov["from"])
        prompts.add(prov["prompt"])
        assert prov["prompt"] and prov["ops"][0]["op"] == "restyle" and prov["ops"][0]["seed"][:3] == [5, ds.scene_ids().index(orig.id), 2]
        keep = {t.target for t in orig.tasks} | {t.goal["object"] for t in orig.tasks if t.goal and "object" in t.goal}
        assert {o.id for o in sc.objects} == keep  # unlabeled distractors were repainted away
        labeled = np.zeros((H, W), bool)
        for o in keep:
            labeled |= orig.load_mask(o)
            assert np.array_equal(sc.load_mask(o), orig.load_mask(o))
        a, b = sc.load_rgb(), orig.load_rgb()
        assert np.array_equal(a[labeled], b[labeled])
        assert np.abs(a.astype(int) - b)[~labeled].mean() > 12.0
        for t, t0 in zip(sc.tasks, orig.tasks, strict=True):
            assert (sc.dir / t.raw["affordance"]).read_bytes() == (orig.dir / t0.raw["affordance"]).read_bytes()
    assert len(prompts) == len(restyled)


def test_prompt_words_drive_the_style():
    rng = np.random.default_rng(0)
    s = style_from_prompt("a scratched red wooden workbench under warm light", rng)
    assert s.material == "wood" and s.wear and s.colour[0] > s.colour[2] and s.tint[0] > s.tint[2]
    s = style_from_prompt("a grey marble countertop in dim evening light", rng)
    assert s.material == "marble" and s.gain < 0.8 and not s.wear


# ---------------------------------------------------------------- paraphrases


def test_paraphrases_keep_meaning_and_never_reach_the_unseen_split(src, augmented):
    ds, out = Dataset(src), Dataset(augmented)
    unseen = {para_lib.normalise(t.instruction) for sc in ds.scenes() for t in sc.tasks if t.instruction_split == "unseen"}
    assert unseen  # the test scenes do have held-out phrasings
    guard = para_lib.UnseenGuard.for_dataset(ds)
    n = 0
    for sid in ds.scene_ids("train"):
        sc = out.scene(sid)
        by_id = {t.id: t for t in sc.tasks}
        for t in sc.tasks:
            assert para_lib.normalise(t.instruction) not in unseen and guard.allows(t.instruction)
            if "-p" in t.id:
                src_t = by_id[t.id.split("-p")[0]]
                assert t.raw["source"]["from"] == f"{sid}/{src_t.id}" and t.instruction != src_t.instruction
                assert t.raw["affordance"] == src_t.raw["affordance"] and t.action == src_t.action and t.part == src_t.part
                assert sc.object(t.target).category in t.instruction
                n += 1
    assert n >= 20
    # val/test scenes are copied unchanged
    for sid in ds.scene_ids("test"):
        assert json.loads((out.scenes_dir / sid / "scene.json").read_text()) == json.loads((ds.scenes_dir / sid / "scene.json").read_text())


def test_the_guard_refuses_held_out_phrasings_even_inside_a_frame():
    g = para_lib.UnseenGuard({"grab the mug for me"}, tuple(grammar.all_phrasings(unseen=True)))
    assert not g.allows("please nudge the mug to the left")
    assert not g.allows("Grab the mug, for me!")
    assert g.allows("please push the mug to the left")
    for tpl in grammar.all_phrasings(unseen=False):  # no seen phrasing looks held out
        assert g.allows(tpl.format(obj="kettle", dir="to the left", goal="bowl"))
    # candidates of "push" include synonyms the grammar holds out ("nudge"): never selected
    from collections import Counter

    c = Counter()
    got = para_lib.select(["nudge the mug to the left", "please push the mug leftwards", "push the cup leftwards"], 3, "push the mug to the left", [("mug",), ("left", "leftwards")], g, None, c)
    assert got == ["please push the mug leftwards"] and c["unseen_split"] == 1 and c["lost_referent"] == 1


# ---------------------------------------------------------------- show, CLI, determinism, resume


def test_show_draws_before_after_pairs(augmented, tmp_path):
    r = iga("data", "show", str(augmented), "--out", str(tmp_path / "sheets"), "--generated", "--max-scenes", "2")
    assert r.returncode == 0, r.stderr
    sheets = sorted((tmp_path / "sheets").glob("*.png"))
    assert [p.stem for p in sheets] == [s for s in Dataset(augmented).scene_ids() if "-" in s][:2]
    import cv2

    img = cv2.imread(str(sheets[0]))
    assert img.shape[1] == 4 * 320 and img.std() > 10


def test_bad_arguments_are_one_line_errors(src, tmp_path):
    r = iga("data", "augment", "--in", str(src), "--out", str(tmp_path / "x"), "--restyle", "1", "--inpaint", "gimp")
    assert r.returncode != 0 and "--inpaint: expected opencv or diffusers:" in r.stderr and "Traceback" not in r.stderr
    r = iga("data", "augment", "--in", str(src), "--out", str(tmp_path / "x"))
    assert r.returncode != 0 and "nothing to do" in r.stderr
    r = iga("data", "augment", "--in", str(src), "--out", str(tmp_path / "x"), "--paraphrases", "1", "--llm", "gpt4")
    assert r.returncode != 0 and "--llm: expected templates or openai:<model>" in r.stderr


def test_kill_mid_augment_then_rerun_equals_an_uninterrupted_run(src, tmp_path):
    args = ["--rotations", "2", "--restyle", "2", "--paraphrases", "1", "--seed", "7"]
    ref = tmp_path / "ref"
    augment(src, ref, Options(rotations=2, restyle=2, paraphrases=1, seed=7), workers=1)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "iga_jax.cli", "data", "augment", "--in", str(src), "--out", str(out), "--workers", "2", *args]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (out / ".jobs").is_dir() or not any((out / ".jobs").glob("*.json")):
            if time.time() > deadline or p.poll() is not None:
                break
            time.sleep(0.05)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the CLI and its spawned workers, mid-run
        p.wait()
    assert not (out / "dataset.json").exists(), "the run finished before it could be killed"
    done = len(list((out / ".jobs").glob("*.json")))
    assert 1 <= done < 6
    # what a kill between mkstemp and rename leaves, whether or not this kill happened to land there
    (out / ".jobs" / ".000005.json.abc123.tmp").write_text("{")
    (out / "scenes" / ".tmp-000005-s0-999").mkdir(parents=True, exist_ok=True)
    r = iga("data", "augment", "--in", str(src), "--out", str(out), "--workers", "2", *args)
    assert r.returncode == 0, r.stderr
    a, b = _digest(ref), _digest(out)
    a.pop("augment.json"), b.pop("augment.json")  # identical too, but holds no output
    assert a == b  # same bytes: nothing lost, nothing duplicated, and 1 worker == 2 workers
    # a rerun with other arguments is refused
    r = iga("data", "augment", "--in", str(src), "--out", str(out), "--rotations", "1")
    assert r.returncode != 0 and "other arguments" in r.stderr
