"""`iga control` end to end on exported tiny bundles: actions, overlay, LLM fallback, bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tests.bundles import H, W, scene_files
from tests.conftest import ROOT, iga

GRASP = "pick up the handle of object 0 (v0)"  # in the synthetic cache's instruction table


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    return scene_files(tmp_path_factory.mktemp("frame"))


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """A safety file for a wide gripper. At this frame's camera (fx 150 px, 0.7 m) the blocks are 14 cm
    wide and the untrained model's map is a broad blob, both beyond the default 85 mm stroke and
    target area; the pipeline tests below use this, the gripper tests the defaults."""
    p = tmp_path_factory.mktemp("safety") / "wide.json"
    p.write_text(json.dumps({"gripper": {"stroke_m": 0.3}, "max_target_area_m2": 1.0}))
    return str(p)


def control(bundle, frame, out, *extra, instruction=GRASP, three_d=False, env=None):
    args = ["control", "--bundle", str(bundle), "--rgb", frame["rgb"], "--instruction", instruction, "--out", str(out), *extra]
    if three_d:
        args += ["--depth", frame["depth"], "--camera", frame["camera"]]
    return iga(*args, env=env)


def one_line_error(r, code):
    assert r.returncode == code, (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("iga control: error:"), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


# --- the card and the preprocessing -------------------------------------------------------------------


def test_card_records_what_the_robot_needs(table_bundle):
    from iga_jax import bundle, preprocess

    card = bundle.check_bundle(table_bundle)
    assert set(card["files"]) == {"decoder.onnx", "vision.onnx", "instructions.npz"}
    assert card["decoder"]["input_names"] == ["vision", "text"] and card["decoder"]["opset"] == 17
    assert card["decoder"]["inputs"]["vision"] == ["B", 8, 8, 32]
    assert card["vision"]["preprocessing"]["mean"] == list(preprocess.CLIP_MEAN)
    assert card["training"]["config"]["name"] == "tiny" and card["step"] == 10
    assert 0 <= card["metrics"]["val"]["top1_hit"] <= 1  # RUN/eval.json
    assert card["encoders"]["vision"]["output_shape"] == [8, 8, 32]
    for part in ("decoder", "vision"):
        assert card[part]["parity"]["batch1"] <= 1e-4 and card[part]["parity"]["batch4"] <= 1e-4


def test_robot_preprocessing_and_features_match_training(table_bundle, tiny_owlvit_dir, frame):
    """The controller's pixels are training's function's, bit for bit; its features match torch."""
    import torch
    from transformers import OwlViTForObjectDetection

    from iga_jax.deploy.inputs import load_rgb
    from iga_jax.deploy.runtime import Perception
    from iga_jax.preprocess import owlvit_pixels

    p = Perception(table_bundle)
    rgb = load_rgb(frame["rgb"])
    px = p.pixels(rgb)
    np.testing.assert_array_equal(px[0], owlvit_pixels(rgb, 128))
    model = OwlViTForObjectDetection.from_pretrained(str(tiny_owlvit_dir)).eval()
    with torch.no_grad():
        ref = model.image_embedder(pixel_values=torch.from_numpy(px))[0].numpy()
    got = p.vision_features(px)
    assert np.abs(got - ref).max() / np.abs(ref).max() < 1e-4


# --- actions -----------------------------------------------------------------------------------------


def test_2d_grasp_with_overlay_and_timings(table_bundle, frame, tmp_path):
    r = control(table_bundle, frame, tmp_path / "a.json", "--overlay", str(tmp_path / "o.png"), "--timing")
    assert r.returncode == 0, r.stderr
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["mode"] == "2d" and a["action"]["frame"] == "image" and a["action"]["primitive"] == "grasp"
    u, v = a["action"]["position"]
    assert 0 <= u < W and 0 <= v < H
    assert -90 <= a["action"]["angle_deg"] < 90
    assert a["target"]["source"] == "affordance" and a["planner"]["planner"] == "rules" and a["fallback"] is False
    for stage in ("text", "preprocess", "vision", "decoder", "plan", "target", "action", "bundle_load", "total"):
        assert a["timings_ms"][stage] >= 0
    assert "vision" in r.stderr and " ms" in r.stderr  # --timing table
    img = cv2.imread(str(tmp_path / "o.png"))
    assert img.shape == (H, W, 3)


def test_3d_grasp_in_base_frame_z_is_h_minus_2cm(table_bundle, frame, tmp_path, wide):
    r = control(table_bundle, frame, tmp_path / "a.json", "--scene", frame["scene"], "--grasp-rule", "paper", "--safety", wide, three_d=True)
    assert r.returncode == 0, r.stderr
    a = json.loads((tmp_path / "a.json").read_text())
    act = a["action"]
    assert a["mode"] == "3d" and act["frame"] == "base" and act["units"] == "m"
    # The paper's rule, recorded as such; it opens the gripper fully (the `wide` safety file's 300 mm stroke).
    assert a["grasp_rule"] == "paper" and act["rule"] == "paper" and act["opening_m"] == pytest.approx(0.3)
    # Flat depth 0.70 m under a camera 0.75 m up: the surface is at h = 0.05 m, so z = 0.03 m.
    assert act["surface_height"] == pytest.approx(0.05, abs=1e-6)
    assert act["position"][2] == pytest.approx(act["surface_height"] - 0.02, abs=1e-12)
    # The grasp point is the affordance peak inside the chosen detection's box.
    x0, y0, x1, y1 = a["target"]["box"]
    u, v = act["pixel"]
    assert x0 <= u < x1 and y0 <= v < y1
    # Base x/y by hand from the pixel: x = (u - cx) z / fx, y = -(v - cy) z / fy.
    assert act["position"][0] == pytest.approx((u - W / 2) * 0.70 / 150.0, abs=1e-3)
    assert act["position"][1] == pytest.approx(-(v - H / 2) * 0.70 / 150.0, abs=1e-3)


def test_3d_map_rule_refuses_a_flat_frame_and_says_why(table_bundle, frame, tmp_path):
    # The frame's depth is one flat plane: nothing stands above the table for the fingers to close on.
    # The default rule (map) measures that from the depth and refuses; the rule is in action.json.
    r = control(table_bundle, frame, tmp_path / "a.json", "--scene", frame["scene"], "--overlay", str(tmp_path / "o.png"), three_d=True)
    assert "rises above the fingertips" in one_line_error(r, 3)
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["refused"] and a["grasp_rule"] == "map" and "rises above" in a["reason"]
    # The overlay of a refusal: the model's map over the frame and the reason band in red.
    o = cv2.imread(str(tmp_path / "o.png"))
    rgb = cv2.imread(frame["rgb"])
    assert o.shape == rgb.shape
    band = o[: o.shape[0] // 4]
    assert ((band[..., 2] > 150) & (band[..., 0] < 150)).any()  # red text of the reason
    assert np.abs(o[o.shape[0] // 2 :].astype(int) - rgb[rgb.shape[0] // 2 :]).max() > 30  # the heatmap is drawn
    r = control(table_bundle, frame, tmp_path / "b.json", "--grasp-rule", "nope", three_d=True)
    assert r.returncode == 2 and "--grasp-rule" in r.stderr


def test_scene_target_follows_the_instruction(minilm_bundle, frame, tmp_path):
    r = control(minilm_bundle, frame, tmp_path / "a.json", "--scene", frame["scene"], instruction="grab the blue mug")
    assert r.returncode == 0, r.stderr
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["target"]["category"] == "blue mug" and a["target"]["chosen_by"] == "named in the instruction"
    u, v = a["action"]["position"]
    assert 100 <= u <= 140 and 70 <= v <= 100  # the affordance peak inside the polygon (fillPoly keeps its edges)
    # The blue mug's mask is a 40x30 box: the jaws close across its short side (vertical on screen).
    assert abs(abs(a["action"]["angle_deg"]) - 90) < 1.0


def test_push_left_in_2d_and_3d(minilm_bundle, frame, tmp_path):
    # At the default 1000 px/m a 13 cm push leaves this 160 px image: refused, not clipped.
    r = control(minilm_bundle, frame, tmp_path / "a.json", "--scene", frame["scene"], instruction="push the red block to the left")
    assert "outside the image" in one_line_error(r, 3)
    safety = tmp_path / "safety.json"
    safety.write_text(json.dumps({"pixels_per_metre": 100}))
    r = control(minilm_bundle, frame, tmp_path / "a.json", "--scene", frame["scene"], "--safety", str(safety),
                instruction="push the red block to the left")
    assert r.returncode == 0, r.stderr
    act = json.loads((tmp_path / "a.json").read_text())["action"]
    assert act["primitive"] == "push" and act["direction"] == pytest.approx([-1.0, 0.0])
    assert act["length"] == pytest.approx(0.13 * 100)
    r = control(minilm_bundle, frame, tmp_path / "b.json", "--scene", frame["scene"], "--safety", str(safety),
                instruction="push the red block to the left", three_d=True)
    assert r.returncode == 0, r.stderr
    act = json.loads((tmp_path / "b.json").read_text())["action"]
    d = np.asarray(act["direction"])
    assert np.linalg.norm(d) == pytest.approx(1.0) and d == pytest.approx([-1.0, 0.0, 0.0], abs=1e-9)  # image -u = base -x here
    assert np.linalg.norm(np.subtract(act["end"], act["start"])) == pytest.approx(0.13)
    # The push the robot replays: down at the approach (the flat frame has no object standing out, so
    # the contact is the affordance point and the approach 1.5 cm behind it), then the 13 cm line.
    assert act["start"] == act["approach"] and not act["object_found"]
    assert np.subtract(act["contact"], act["approach"]) == pytest.approx([-0.015, 0.0, 0.0], abs=1e-9)


def test_llm_planner_fallback_is_logged_in_the_action(minilm_bundle, frame, tmp_path):
    from tests.test_planner import FakeLLM

    server = FakeLLM()
    server.mode = "invalid"
    try:
        env = {"OPENAI_BASE_URL": server.url, "OPENAI_API_KEY": "k", "IGA_LLM_CACHE": str(tmp_path / "cache")}
        r = control(minilm_bundle, frame, tmp_path / "a.json", "--scene", frame["scene"], "--planner", "llm:test-vlm",
                    "--llm-retries", "1", instruction="push the red block toward the blue mug", env=env)
        assert r.returncode == 0, r.stderr
        a = json.loads((tmp_path / "a.json").read_text())
        assert a["fallback"] is True and "invalid reply" in a["planner"]["fallback_reason"]
        assert a["planner"]["planner"] == "llm:test-vlm" and len(server.requests) == 2
        assert "falling back to rules" in r.stderr
        # Rules: toward the mug's box centre (120, 85) from the block, i.e. right and down.
        dx, dy = a["action"]["direction"]
        assert dx > 0 and dy > 0
        server.mode = "valid"
        server.reply = {"primitive": "grasp", "target": 1, "end_point": None, "reason": "mug"}
        r = control(minilm_bundle, frame, tmp_path / "b.json", "--scene", frame["scene"], "--planner", "llm:test-vlm",
                    instruction="push the red block toward the blue mug", env=env)
        b = json.loads((tmp_path / "b.json").read_text())
        assert b["fallback"] is False and b["action"]["primitive"] == "grasp" and b["target"]["category"] == "blue mug"
    finally:
        server.close()


# --- bad input: one line, a specific exit code --------------------------------------------------------


def test_bad_rgb(table_bundle, frame, tmp_path):
    cv2.imwrite(str(tmp_path / "rgb16.png"), np.zeros((H, W, 3), np.uint16))
    f = {**frame, "rgb": str(tmp_path / "rgb16.png")}
    assert "uint8" in one_line_error(control(table_bundle, f, tmp_path / "a.json"), 10)
    cv2.imwrite(str(tmp_path / "gray.png"), np.zeros((H, W), np.uint8))
    f = {**frame, "rgb": str(tmp_path / "gray.png")}
    assert "3 colour channels" in one_line_error(control(table_bundle, f, tmp_path / "a.json"), 10)
    cv2.imwrite(str(tmp_path / "rgba.png"), np.zeros((H, W, 4), np.uint8))
    f = {**frame, "rgb": str(tmp_path / "rgba.png")}
    assert "4-channel" in one_line_error(control(table_bundle, f, tmp_path / "a.json"), 10)


def test_bad_depth(table_bundle, frame, tmp_path):
    cv2.imwrite(str(tmp_path / "zeros.png"), np.zeros((H, W), np.uint16))
    np.save(tmp_path / "nan.npy", np.full((H, W), np.nan, np.float32))
    np.save(tmp_path / "mm.npy", np.full((H, W), 700.0, np.float32))  # millimetres given as float "metres"
    for name, text in (("zeros.png", "zero"), ("nan.npy", "NaN"), ("mm.npy", "millimetres")):
        f = {**frame, "depth": str(tmp_path / name)}
        assert text in one_line_error(control(table_bundle, f, tmp_path / "a.json", three_d=True), 11)


def test_bad_instruction(table_bundle, frame, tmp_path):
    assert "empty" in one_line_error(control(table_bundle, frame, tmp_path / "a.json", instruction="   "), 12)
    assert "10000 characters" in one_line_error(control(table_bundle, frame, tmp_path / "a.json", instruction="x" * 10000), 12)
    line = one_line_error(control(table_bundle, frame, tmp_path / "a.json", instruction="pick up the handel of object 0 (v0)"), 12)
    assert "not in this bundle's table" in line and "nearest" in line and "pick up the handle of object 0 (v0)" in line


def write_sealed(bundle, card):
    """Write an edited card with a fresh seal, as a careless hand re-seal would."""
    from iga_jax import bundle as bundle_fmt
    from iga_jax import io

    io.atomic_write_json(bundle / "model_card.json", bundle_fmt.seal_card(card))


def test_the_robot_runs_the_map_head_its_card_names(table_bundle, frame, tmp_path):
    """Each head the card may name is run as named (iga_jax.bundle.affordance_map); any other head
    is refused before a session is built."""
    from iga_jax.deploy.inputs import load_rgb
    from iga_jax.deploy.runtime import Perception

    card = json.loads((table_bundle / "model_card.json").read_text())
    assert card["map"]["activation"] == card["decoder"]["activation"] == "relu_softmax_fallback"
    b = tmp_path / "b"
    shutil.copytree(table_bundle, b)
    card["map"]["activation"] = "spatial_softmax"
    write_sealed(b, card)
    p = Perception(b)
    rgb = load_rgb(frame["rgb"])
    feats = p.vision_features(p.pixels(rgb))
    text = p.text_embedding(GRASP)
    e = p.decoder_entry
    logits = p.decoder.run([e["output_name"]], {e["input_names"][0]: feats, e["input_names"][1]: text})[0][0]
    hw = logits.shape
    soft = p.affordance(feats, text, hw)  # at the decoder's own size the resize is the identity
    np.testing.assert_allclose(soft, np.exp(logits - logits.max()), rtol=1e-5)
    assert soft.max() == pytest.approx(1.0) and np.unravel_index(soft.argmax(), hw) == np.unravel_index(logits.argmax(), hw)
    card["map"]["activation"] = "relu"
    write_sealed(b, card)
    np.testing.assert_allclose(Perception(b).affordance(feats, text, hw), np.maximum(logits, 0), rtol=1e-5)
    fallback = Perception(table_bundle).affordance(feats, text, hw)
    want = np.maximum(logits, 0) if logits.max() > 0 else np.exp(logits - logits.max())
    np.testing.assert_allclose(fallback, want, rtol=1e-5)
    card["map"]["activation"] = "sigmoid"
    write_sealed(b, card)
    assert "map.activation: expected one of relu_softmax_fallback, spatial_softmax, relu, found 'sigmoid'" in one_line_error(control(b, frame, tmp_path / "a.json"), 8)


def test_tampered_and_mismatched_bundles(table_bundle, frame, tmp_path):
    b = tmp_path / "b"
    shutil.copytree(table_bundle, b)
    data = bytearray((b / "decoder.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (b / "decoder.onnx").write_bytes(bytes(data))
    assert "sha256 mismatch" in one_line_error(control(b, frame, tmp_path / "a.json"), 8)
    shutil.rmtree(b)
    shutil.copytree(table_bundle, b)
    card = json.loads((b / "model_card.json").read_text())
    card["text"]["dim"] = 384
    write_sealed(b, card)  # a consistently re-sealed card: the deeper checks must still catch it
    assert "mismatched bundle" in one_line_error(control(b, frame, tmp_path / "a.json"), 8)
    (b / "instructions.npz").unlink()
    assert "missing" in one_line_error(control(b, frame, tmp_path / "a.json"), 8)
    # A card edited to another input size than vision.onnx was exported at.
    shutil.rmtree(b)
    shutil.copytree(table_bundle, b)
    card = json.loads((b / "model_card.json").read_text())
    card["vision"]["input_size"], card["vision"]["input_shape"] = 256, ["B", 3, 256, 256]
    write_sealed(b, card)  # a consistently re-sealed card: the deeper checks must still catch it
    assert "in the ONNX file" in one_line_error(control(b, frame, tmp_path / "a.json"), 8)


def test_intrinsics_that_do_not_match_the_image(table_bundle, frame, tmp_path):
    cam = json.loads(open(frame["camera"]).read())
    cam["width"], cam["height"] = 640, 480
    (tmp_path / "cam.json").write_text(json.dumps(cam))
    f = {**frame, "camera": str(tmp_path / "cam.json")}
    assert "640x480" in one_line_error(control(table_bundle, f, tmp_path / "a.json", three_d=True), 13)


def test_target_outside_the_workspace_is_refused_with_exit_3(table_bundle, frame, tmp_path):
    safety = tmp_path / "safety.json"
    safety.write_text(json.dumps({"workspace": {"x": [0.5, 0.9], "y": [-0.2, 0.2], "z": [0.0, 0.3]}}))
    # The paper rule: the flat test frame has nothing the map rule could close on (refused earlier).
    r = control(table_bundle, frame, tmp_path / "a.json", "--safety", str(safety), "--grasp-rule", "paper", three_d=True)
    assert "outside the workspace" in one_line_error(r, 3)
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["refused"] is True and a["action"] is None and "outside the workspace" in a["reason"]


def test_grasp_wider_than_the_stroke_is_refused_naming_the_limit(table_bundle, frame, tmp_path, wide):
    # The red block is 30 px = 14 cm across at this camera: an 85 mm gripper cannot close on it. The paper
    # rule emits that width as it is (the map rule refuses earlier, in the geometry); safety is the last check.
    r = control(table_bundle, frame, tmp_path / "a.json", "--scene", frame["scene"], "--grasp-rule", "paper", three_d=True)
    line = one_line_error(r, 3)
    assert "gripper.stroke_m = 0.085" in line and "width_m" in line
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["refused"] is True and "gripper.stroke_m" in a["reason"]
    # The same frame with a wider gripper in the safety file: accepted, its width under the new stroke.
    r = control(table_bundle, frame, tmp_path / "b.json", "--scene", frame["scene"], "--safety", wide, "--grasp-rule", "paper", three_d=True)
    assert r.returncode == 0, r.stderr
    assert 0.085 < json.loads((tmp_path / "b.json").read_text())["action"]["width_m"] <= 0.3


def test_target_region_over_several_objects_is_refused(table_bundle, frame, tmp_path):
    # No scene masks: the target is the map's connected region, far larger than one object here.
    safety = tmp_path / "s.json"
    safety.write_text(json.dumps({"gripper": {"stroke_m": 0.3}, "max_target_area_m2": 0.001}))
    # (The paper rule: on this flat frame the map rule already refuses in the geometry.)
    r = control(table_bundle, frame, tmp_path / "a.json", "--safety", str(safety), "--grasp-rule", "paper", three_d=True)
    line = one_line_error(r, 3)
    assert "max_target_area_m2 = 0.001" in line and "no clear peak region" in line


def test_safety_limits_unit():
    """check_action alone, on hand-made actions: each refusal names its limit; the area uses the depth."""
    from iga_jax.deploy.geometry import Intrinsics
    from iga_jax.deploy.safety import SafetyConfig, check_action, target_area_m2
    from iga_jax.errors import SafetyRefusal

    cfg = SafetyConfig()
    grasp3 = {"primitive": "grasp", "frame": "base", "position": [0.0, 0.0, 0.1], "angle_deg": 0.0, "width_m": 0.08, "depth": 0.5}
    check_action(grasp3, cfg)
    for bad, needle in [({"width_m": 0.0851}, "gripper.stroke_m"), ({"width_m": float("nan")}, "not finite"),
                        ({"position": [0.0, 0.0, 0.9]}, "workspace.z")]:
        with pytest.raises(SafetyRefusal, match=needle):
            check_action({**grasp3, **bad}, cfg)
    grasp2 = {"primitive": "grasp", "frame": "image", "position": [10.0, 10.0], "angle_deg": 0.0, "width_px": 90.0, "width_m_estimate": 0.09}
    with pytest.raises(SafetyRefusal, match="width_m_estimate.*gripper.stroke_m"):
        check_action(grasp2, cfg, (100, 100))
    K = Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)
    # 1 px at 0.5 m and f = 500 px is 1 mm square: 59990 px = 0.05999 m^2 is under the 0.06 limit, 60100 over.
    target = {"source": "affordance", "mask_area_px": 59990}
    assert target_area_m2(grasp3, cfg, target, K) == pytest.approx(0.05999)
    check_action(grasp3, cfg, target=target, intrinsics=K)
    with pytest.raises(SafetyRefusal, match="max_target_area_m2"):
        check_action(grasp3, cfg, target={**target, "mask_area_px": 60100}, intrinsics=K)
    check_action(grasp3, cfg, target={"source": "scene", "mask_area_px": 10**6}, intrinsics=K)  # one object's own mask


def test_default_safety_file_documents_every_limit():
    import dataclasses

    from iga_jax.deploy.safety import SafetyConfig, load_safety

    raw = json.loads((ROOT / "deploy" / "default_safety.json").read_text())
    fields = {f.name for f in dataclasses.fields(SafetyConfig)} - {"source"}
    assert set(raw["_limits"]) == fields and fields <= set(raw)
    cfg = load_safety(ROOT / "deploy" / "default_safety.json")
    assert dataclasses.replace(cfg, source="x") == dataclasses.replace(SafetyConfig(), source="x")


def test_a_safety_file_with_the_dropped_push_z_offset_is_refused_by_name(tmp_path):
    # The field was documented as the push's depth below the surface but never read: a user who
    # set it would believe the push runs where it does not. The push height is planned instead.
    from iga_jax.deploy.safety import load_safety
    from iga_jax.errors import ConfigError

    p = tmp_path / "safety.json"
    p.write_text(json.dumps({"push_z_offset_m": 0.05, "push_length_m": 0.13}))
    with pytest.raises(ConfigError, match=r"push_z_offset_m is no longer a setting.*delete the field") as e:
        load_safety(p)
    assert str(p) in str(e.value)
    p.write_text(json.dumps({"push_length_m": 0.1}))
    assert load_safety(p).push_length_m == pytest.approx(0.1)


# --- the robot side imports no training stack ---------------------------------------------------------

HEAVY = ("jax", "flax", "torch", "tensorflow", "transformers", "optax", "orbax")


def test_control_help_and_imports_without_jax(table_bundle, frame, tmp_path, wide):
    code = f"""
import sys
for m in {HEAVY!r}:
    sys.modules[m] = None  # any import of them now fails
from iga_jax.cli import main
try:
    main(["control", "--help"])
except SystemExit as e:
    assert e.code == 0, e.code
rc = main(["control", "--bundle", {str(table_bundle)!r}, "--rgb", {frame["rgb"]!r}, "--instruction", {GRASP!r},
           "--out", {str(tmp_path / "a.json")!r}, "--depth", {frame["depth"]!r}, "--camera", {frame["camera"]!r}, "--grasp-rule", "paper",
           "--safety", {wide!r}])
assert rc == 0, rc
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "--planner" in r.stdout and "--overlay" in r.stdout
    assert json.loads((tmp_path / "a.json").read_text())["mode"] == "3d"


def test_ur5_dry_run_prints_the_waypoints(table_bundle, frame, tmp_path, wide):
    r = control(table_bundle, frame, tmp_path / "a.json", "--robot", "ur5", "--dry-run", "--grasp-rule", "paper", "--safety", wide, three_d=True)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith('{"robot"')]
    assert [x["name"] for x in lines] == ["open", "pre_grasp", "guard_start", "descend", "close", "lift"]
    assert lines[0]["width"] == pytest.approx(0.3)  # the opening the grasp asked for (the paper rule: fully open, `wide`'s stroke)
    a = json.loads((tmp_path / "a.json").read_text())
    assert lines[3]["pose"][:3] == pytest.approx(a["action"]["position"], abs=1e-6)
    # The descent is the action's guarded move: down to the plan, stopped early by contact (deploy/guarded.py).
    assert lines[3]["guard"] == a["action"]["guarded"] and lines[3]["guard"]["until_z"] == pytest.approx(a["action"]["position"][2], abs=1e-5)
    assert lines[2]["pose"][2] == pytest.approx(a["action"]["position"][2] + 0.02, abs=1e-6) and lines[0]["gripper_driver"] == "digital_output"
    assert a["waypoints"][1]["pose"][2] == pytest.approx(a["action"]["position"][2] + 0.10, abs=1e-6)
    # 2-D actions cannot drive a robot: a clear error, not a crash.
    r = control(table_bundle, frame, tmp_path / "b.json", "--robot", "ur5", "--dry-run")
    assert "3-D action" in one_line_error(r, 2)


def test_serve_over_http(table_bundle, frame, tmp_path, wide):
    import base64
    import urllib.error
    import urllib.request

    safety = tmp_path / "safety.json"
    safety.write_text(json.dumps({"workspace": {"x": [0.5, 0.9], "y": [-0.2, 0.2], "z": [0.0, 0.3]}}))
    proc = subprocess.Popen([sys.executable, "-m", "iga_jax.cli", "serve", "--bundle", str(table_bundle), "--camera", frame["camera"],
                             "--safety", wide, "--grasp-rule", "paper", "--port", "0"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = json.loads(proc.stdout.readline())["listening"]

        def post(body):
            req = urllib.request.Request(f"{url}/v1/act", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
            try:
                with urllib.request.urlopen(req, timeout=60) as r:
                    return r.status, json.loads(r.read())
            except urllib.error.HTTPError as e:
                return e.code, json.loads(e.read())

        rgb = base64.b64encode(open(frame["rgb"], "rb").read()).decode()
        depth = base64.b64encode(open(frame["depth"], "rb").read()).decode()
        code, a = post({"rgb_png": rgb, "instruction": GRASP, "scene": json.loads(open(frame["scene"]).read())})
        assert code == 200 and a["mode"] == "2d" and a["action"]["primitive"] == "grasp" and a["target"]["source"] == "scene"
        code, a = post({"rgb_png": rgb, "depth_png": depth, "instruction": GRASP})
        assert code == 200 and a["mode"] == "3d" and a["action"]["position"][2] == pytest.approx(0.03, abs=1e-6)
        code, e = post({"rgb_png": rgb, "instruction": ""})
        assert code == 422 and e["exit_code"] == 12
        code, e = post({"rgb_png": "!!", "instruction": GRASP})
        assert code == 422 and e["exit_code"] == 10
        with urllib.request.urlopen(f"{url}/v1/health", timeout=10) as r:
            h = json.loads(r.read())
            assert h["step"] == 10 and r.headers["X-Request-Id"] == h["request_id"]
        # Metrics count what happened: 4 model requests, 2 refused as bad input, latencies recorded.
        with urllib.request.urlopen(f"{url}/v1/metrics", timeout=10) as r:
            m = json.loads(r.read())
        assert m["act_requests"] == 4 and m["refusals"]["bad_input"] == 2 and m["by_status"]["200"] >= 3
        assert m["latency_ms"]["window"] == 4 and 0 < m["latency_ms"]["p50"] <= m["latency_ms"]["p99"] and m["in_flight"] == 0
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    # A server with a workspace that excludes the target refuses with 409.
    proc = subprocess.Popen([sys.executable, "-m", "iga_jax.cli", "serve", "--bundle", str(table_bundle), "--camera", frame["camera"],
                             "--safety", str(safety), "--grasp-rule", "paper", "--port", "0"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = json.loads(proc.stdout.readline())["listening"]
        code, e = post({"rgb_png": rgb, "depth_png": depth, "instruction": GRASP})
        assert code == 409 and e["exit_code"] == 3 and "outside the workspace" in e["error"]
    finally:
        proc.terminate()
        proc.wait(timeout=30)
