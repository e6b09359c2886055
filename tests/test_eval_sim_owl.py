"""box-center-owl: an OWL-ViT detection head loaded with from_pretrained, acting at its box's centre.

The detectors are tiny random-weight OWL-ViTs saved with save_pretrained into tmp_path, with a
processor (OWL-ViT's image processor + a tiny CLIP tokenizer) saved the same way, and loaded back
through `OwlViTProcessor/OwlViTForObjectDetection.from_pretrained`, as a user's checkpoint is.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from iga_jax.deploy.safety import SafetyConfig
from iga_jax.gripper import Gripper
from tests.conftest import iga

WIDE = SafetyConfig(gripper=Gripper(stroke_m=0.3))  # these tests pin box centres, not what a gripper can close on

pytest.importorskip("transformers")
pytest.importorskip("torch")

W, H = 160, 120


def tiny_detector(path, image_size=128, patch=16):
    """A random OWL-ViT whose detection head runs: the class head needs projection_dim == the text width."""
    import torch
    from transformers import OwlViTConfig, OwlViTForObjectDetection

    cfg = OwlViTConfig(
        vision_config=dict(image_size=image_size, patch_size=patch, hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64),
        text_config=dict(vocab_size=1000, hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                         max_position_embeddings=16, pad_token_id=0, bos_token_id=1, eos_token_id=2),
        projection_dim=32,
    )
    torch.manual_seed(0)
    OwlViTForObjectDetection(cfg).eval().save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def owl_dir(tmp_path_factory):
    """A tiny OWL-ViT (128 px, patch 16: 64 boxes) with its processor, as a user would save one."""
    from iga_jax.closedloop import owl
    from iga_jax.encoders import owlvit

    d = tiny_detector(tmp_path_factory.mktemp("owl") / "tiny-owl")
    owlvit.save_processor(d, owl.query_words(), image_size=128, max_length=16)
    return d


@pytest.fixture(scope="module")
def detector(owl_dir):
    from iga_jax.closedloop.owl import OwlDetector

    return OwlDetector.load(str(owl_dir))


def _obs(instruction="pick up the mug", rgb=None):
    """A 160x120 frame, a flat table 0.7 m below a camera looking straight down, a mug and a bowl."""
    from iga_jax.closedloop.methods import Detection, Observation
    from iga_jax.deploy.geometry import Intrinsics
    from iga_jax.deploy.inputs import Camera

    if rgb is None:
        rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 0.70, np.float32)
    T = np.array([[1, 0, 0, 0.0], [0, -1, 0, 0.0], [0, 0, -1, 0.75], [0, 0, 0, 1]])
    cam = Camera(Intrinsics(W, H, 150.0, 150.0, W / 2, H / 2), T, None, "test")
    dets = [Detection("bowl", (5.0, 5.0, 45.0, 40.0)), Detection("mug", (90.0, 50.0, 150.0, 110.0))]
    return Observation(rgb, depth, cam, instruction, dets)


def test_processor_tokenizes_categories_whole(owl_dir):
    from transformers import OwlViTProcessor

    proc = OwlViTProcessor.from_pretrained(owl_dir)
    ids = proc(text=[["a photo of a scissors"]], return_tensors="pt")["input_ids"][0]
    toks = proc.tokenizer.convert_ids_to_tokens(ids)
    assert toks[:7] == ["<|startoftext|>", "a</w>", "photo</w>", "of</w>", "a</w>", "scissors</w>", "<|endoftext|>"]
    assert len(ids) == 16 and int(ids.max()) == proc.tokenizer.convert_tokens_to_ids("<|endoftext|>")  # the text tower pools there
    assert len(proc.tokenizer) <= 1000  # the tiny text tower's vocab_size


def test_detect_returns_a_box_inside_the_image(detector):
    rgb = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
    logits, scores, boxes = detector.raw(rgb, "a photo of a mug")
    assert boxes.shape == (64, 4) and scores.shape == logits.shape == (64,)  # one box per 16-px patch of 128 px
    b = detector.detect(rgb, "mug")
    x0, y0, x1, y1 = b.box
    assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
    assert b.query == "a photo of a mug" and 0.0 <= b.score <= 1.0
    assert abs(b.score - scores.max()) < 1e-6 or b.score == 1.0  # the best box by logit (saturated sigmoids tie)


def test_box_center_owl_acts_at_the_detected_box_centre(detector, monkeypatch):
    """Pin the detector's output to known boxes: the action's pixel must be the best box's centre."""
    from iga_jax.closedloop.methods import BoxCenterOwl

    boxes = np.array([[0, 0, 20, 20], [100, 60, 141, 101], [20, 80, 60, 118]], np.float64)  # best: centre (120, 80)
    queries = []

    def raw(rgb, query):
        queries.append(query)
        logits = np.array([1.0, 4.0, 2.0])
        return logits, 1 / (1 + np.exp(-logits)), boxes

    monkeypatch.setattr(detector, "raw", raw)
    m = BoxCenterOwl("unused", detector=detector)
    m.grasp_rule = "paper"  # the frame's depth is one flat plane: the map rule finds nothing to close on
    m.safety = WIDE  # the 41 px box is 9.3 cm at this camera, past the default 85 mm stroke
    res = m.act(_obs("pick up the mug"))
    assert queries == ["a photo of a mug"]  # queried with the planner's target's category
    act = res.result["action"]
    assert act["primitive"] == "grasp" and act["pixel"] == [120, 80]
    info = res.info["box"]
    assert info["box"] == [100, 60, 141, 101] and info["above_threshold"] and info["n_above"] == 3 and info["category"] == "mug"
    # The grasp point is the deprojection of that pixel: 0.7 m below a camera 0.75 m above the base.
    x, y = (120 - W / 2) * 0.7 / 150.0, -(80 - H / 2) * 0.7 / 150.0
    assert abs(act["position"][0] - x) < 0.01 and abs(act["position"][1] - y) < 0.01


def test_below_threshold_takes_the_best_box_and_says_so(detector, monkeypatch):
    from iga_jax.closedloop.methods import BoxCenterOwl

    boxes = np.array([[-30, -20, 41, 31], [60, 60, 80, 80]], np.float64)  # best box runs off the image: clipped to 0..41 x 0..31

    def raw(rgb, query):
        logits = np.array([-3.0, -6.0])
        return logits, 1 / (1 + np.exp(-logits)), boxes

    monkeypatch.setattr(detector, "raw", raw)
    m = BoxCenterOwl("unused", detector=detector)
    m.grasp_rule = "paper"  # a flat frame (see above)
    m.safety = WIDE
    res = m.act(_obs("pick up the bowl"))
    info = res.info["box"]
    assert info["box"] == [0, 0, 41, 31] and not info["above_threshold"] and info["n_above"] == 0
    assert info["score"] < 0.1 and info["threshold"] == 0.1
    assert res.result["action"]["pixel"] == [20, 15]  # the clipped box's centre


def test_random_checkpoint_gets_a_processor_and_the_bundle_names_it(tmp_path):
    """The default source: the bundle's recorded vision encoder; a random-weight one without a
    tokenizer gets one written beside its weights (which keep their hash), then loads offline."""
    from iga_jax.closedloop import owl
    from iga_jax.encoders import owlvit, weights
    from iga_jax.errors import ConfigError

    enc = tiny_detector(tmp_path / "enc")
    (enc / "iga_random.json").write_text(json.dumps({"variant": "test", "seed": 0}))
    sha = weights.hash_files(enc, owlvit.WEIGHT_FILES)
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "model_card.json").write_text(json.dumps({"encoders": {"vision": {"name": f"owlvit:{enc}", "weights_sha256": sha}}}))
    src = owl.resolve_source(None, str(bundle))
    assert src.model == str(enc) and src.random_weights and "bundle" in src.origin and "RANDOM" in src.describe()
    assert not owlvit.has_processor(enc)
    owl.ensure_processor(src)
    assert owlvit.has_processor(enc) and weights.hash_files(enc, owlvit.WEIGHT_FILES) == sha
    b = owl.OwlDetector.load(src.model).detect(np.zeros((H, W, 3), np.uint8), "kettle")
    assert 0 <= b.box[0] < b.box[2] <= W and 0 <= b.box[1] < b.box[3] <= H
    # --owl wins over the bundle; a bundle whose encoder directory now holds other weights is refused.
    assert owl.resolve_source(str(enc), str(bundle)).origin == "--owl"
    (bundle / "model_card.json").write_text(json.dumps({"encoders": {"vision": {"name": f"owlvit:{enc}", "weights_sha256": "0" * 64}}}))
    with pytest.raises(ConfigError, match="other weights"):
        owl.resolve_source(None, str(bundle))
    # A user's checkpoint without a tokenizer is refused rather than given a made-up one.
    user = tmp_path / "user"
    shutil.copytree(enc, user, ignore=shutil.ignore_patterns("iga_random.json", "tokenizer*", "processor_config.json"))
    with pytest.raises(ConfigError, match="no tokenizer"):
        owl.ensure_processor(owl.resolve_source(str(user)))


def test_default_without_owl_bundle_is_the_random_demo_owlvit(tmp_path, monkeypatch):
    """No --owl and no OWL-ViT bundle: owlvit-random:demo, generated under IGA_HOME (768 px)."""
    from iga_jax.closedloop import owl

    monkeypatch.setenv("IGA_HOME", str(tmp_path / "home"))
    src = owl.resolve_source(None)
    assert src.model == str(tmp_path / "home" / "encoders" / "owlvit-random-demo-seed0") and src.random_weights
    owl.ensure_processor(src)
    det = owl.OwlDetector.load(src.model)
    assert det.processor.image_processor.size["height"] == 768
    b = det.detect(np.zeros((480, 640, 3), np.uint8), "mug")
    assert 0 <= b.box[0] < b.box[2] <= 640 and 0 <= b.box[1] < b.box[3] <= 480


@pytest.mark.parametrize("bad", ["missing", "no-config", "no-processor", "broken-head"])
def test_bad_owl_is_one_line(tmp_path, tiny_owlvit_dir, owl_dir, bad):
    if bad == "no-processor":
        tiny_detector(tmp_path / "noproc")
    if bad == "broken-head":
        # tests/bundles' OWL-ViT (projection_dim 16 != text width 32) loads, but its class head cannot run.
        shutil.copytree(tiny_owlvit_dir, tmp_path / "broken")
        shutil.copy(owl_dir / "tokenizer.json", tmp_path / "broken")
        shutil.copy(owl_dir / "tokenizer_config.json", tmp_path / "broken")
        shutil.copy(owl_dir / "processor_config.json", tmp_path / "broken")
    owl = {"missing": str(tmp_path / "nope"), "no-config": str(tmp_path), "no-processor": str(tmp_path / "noproc"),
           "broken-head": str(tmp_path / "broken")}[bad]
    needle = {"missing": "not a directory", "no-config": "no config.json", "no-processor": "no tokenizer", "broken-head": "fails on a test frame"}[bad]
    r = iga("eval", "sim", "--methods", "box-center-owl", "--owl", owl, "--scenes", "1", "--tasks", "1", "--report", str(tmp_path / "r"))
    assert r.returncode != 0
    assert needle in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "r" / "results.json").exists()


def test_closed_loop_box_center_owl(tmp_path, owl_dir):
    pytest.importorskip("pybullet")
    rep = tmp_path / "rep"
    r = iga("eval", "sim", "--methods", "box-center-owl,box-center-gt", "--owl", str(owl_dir), "--scenes", "1", "--tasks", "2",
            "--size", "320x240", "--workers", "1", "--report", str(rep), timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads((rep / "results.json").read_text())
    assert [t["method"] for t in res["results"]] == ["box-center-owl"] * 2 + ["box-center-gt"] * 2
    assert res["method_options"]["owl"] == str(owl_dir) and res["method_options"]["owl_origin"] == "--owl"
    assert res["method_options"]["owl_random_weights"] is False  # a user's directory: no iga_random.json
    for t in res["results"]:
        if t["method"] != "box-center-owl":
            continue
        box = t["method_info"]["box"]
        assert box["source"] == "owl-vit" and box["query"] == f"a photo of a {box['category']}"
        x0, y0, x1, y1 = box["box"]
        assert 0 <= x0 < x1 <= 320 and 0 <= y0 < y1 <= 240
        assert isinstance(box["above_threshold"], bool) and t["timings_s"]["method"] > 0
    md = (rep / "report.md").read_text()
    assert "box-center-owl: Box centre, OWL-ViT" in md and "box-center-gt" in md and "a photo of a <category>" in md
    assert "box-center-owl" in r.stdout


def test_bundle_of_another_encoder_falls_back_to_the_random_demo_owlvit(tmp_path, monkeypatch):
    """An EfficientNet bundle has no detection head: box-center-owl uses the random demo OWL-ViT, not the card."""
    from iga_jax.closedloop import owl

    monkeypatch.setenv("IGA_HOME", str(tmp_path / "home"))
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "model_card.json").write_text(json.dumps({"encoders": {"vision": {"name": "effnet-lite0"}}}))
    src = owl.resolve_source(None, str(bundle))
    assert src.model == str(tmp_path / "home" / "encoders" / "owlvit-random-demo-seed0") and src.random_weights
    assert "owlvit-random:demo" in src.origin
