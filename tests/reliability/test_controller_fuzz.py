# ruff: noqa: I001 - import order differs until the controller is in the tree
"""5. Hostile inputs to the controller: hypothesis throws malformed images, depth, intrinsics,
instructions and scene files at the `iga control` input path and the controller.

Each case writes its inputs to files and runs what `iga control` runs (deploy/cli.py): the
loaders of deploy/inputs.py, then iga_jax.deploy.controller.control on the exported tiny bundle. Outcomes:
  refusal  an IgaError (one line, an exit code): the clean way to say no
  action   checked here independently of deploy/safety.py: every number finite, a 3-D point
           inside the workspace, a 2-D point inside the image
  crash    any other exception (a traceback): must be 0
"""

from __future__ import annotations

import importlib
import json
import math
import traceback
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("iga_jax.deploy.controller", reason="the controller is not in this tree yet")
hyp = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from iga_jax.errors import IgaError  # noqa: E402
from tests.reliability.report import FULL, Row, size  # noqa: E402

GOOD_INSTRUCTION = "pick up the handle of object 0 (v0)"  # in the tiny bundle's instruction table
W, H = 160, 120
TOWARD = [[1, 0, 0, 0.0], [0, -1, 0, 0.0], [0, 0, -1, 0.75], [0, 0, 0, 1]]  # camera 0.75 m above, looking down


def _finite_json(x):
    return json.dumps(x, allow_nan=True)


# --- strategies: each draws one hostile (or, sometimes, valid) input --------------------------------

dims = st.one_of(st.integers(0, 12), st.integers(13, 400), st.just(H), st.sampled_from([1, 2, 3000]))


@st.composite
def rgbs(draw):
    kind = draw(st.sampled_from(["good", "shape", "dtype", "empty", "huge", "png16", "garbage"]))
    if kind == "good":
        return ("npy", np.random.default_rng(draw(st.integers(0, 9))).integers(0, 256, (H, W, 3), dtype=np.uint8))
    if kind == "empty":
        return ("npy", np.zeros((0, draw(st.integers(0, 5)), 3), np.uint8))
    if kind == "huge":
        return ("npy", np.full((2400, 3200, 3), 128, np.uint8))
    if kind == "png16":
        return ("png", np.full((H, W, 3), 40000, np.uint16))
    if kind == "garbage":
        return ("bytes", draw(st.binary(max_size=64)))
    h, w = draw(dims), draw(dims)
    if h * w > 4_000_000:
        h, w = 64, 64
    c = draw(st.sampled_from([None, 1, 2, 3, 4, 5]))
    dtype = draw(st.sampled_from([np.uint8, np.uint16, np.float32, np.float64, np.int8, np.bool_])) if kind == "dtype" else np.uint8
    shape = (h, w) if c is None else (h, w, c)
    return ("npy", (np.random.default_rng(0).random(shape) * 255).astype(dtype))


@st.composite
def depths(draw):
    kind = draw(st.sampled_from(["none", "good", "nan", "inf", "zeros", "negative", "mm", "partial_nan", "wrong_size", "uint16", "3ch"]))
    if kind == "none":
        return None
    base = np.full((H, W), 0.7, np.float32)
    if kind == "good":
        return base
    if kind == "nan":
        return np.full((H, W), np.nan, np.float32)
    if kind == "inf":
        return np.full((H, W), np.inf, np.float32)
    if kind == "zeros":
        return np.zeros((H, W), np.float32)
    if kind == "negative":
        return -base
    if kind == "mm":
        return base * 1000
    if kind == "partial_nan":
        d = base.copy()
        d[draw(st.integers(0, H - 1)):, :] = draw(st.sampled_from([np.nan, np.inf, -1.0, 0.0]))
        return d
    if kind == "wrong_size":
        return np.full((draw(st.integers(1, 300)), draw(st.integers(1, 300))), 0.7, np.float32)
    if kind == "uint16":
        return np.full((H, W), 700, np.uint16)
    return np.full((H, W, 3), 0.7, np.float32)


number = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10_000), st.just(0), st.text(max_size=3), st.none())


@st.composite
def cameras(draw):
    kind = draw(st.sampled_from(["good", "intrinsics", "singular", "not_rigid", "shape", "garbage", "scale"]))
    cam = {"width": W, "height": H, "fx": 150.0, "fy": 150.0, "cx": W / 2, "cy": H / 2, "depth_scale": 0.001, "T_base_camera": TOWARD}
    if kind == "intrinsics":
        for k in draw(st.lists(st.sampled_from(["width", "height", "fx", "fy", "cx", "cy"]), min_size=1, max_size=3)):
            cam[k] = draw(number)
    elif kind == "singular":
        cam["T_base_camera"] = [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]
    elif kind == "not_rigid":
        cam["T_base_camera"] = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    elif kind == "shape":
        cam["T_base_camera"] = draw(st.lists(st.lists(number, max_size=5), max_size=5))
    elif kind == "garbage":
        return draw(st.text(max_size=40))
    elif kind == "scale":
        cam["depth_scale"] = draw(number)
    return _finite_json(cam)


@st.composite
def instructions(draw):
    kind = draw(st.sampled_from(["good", "spaced", "empty", "long", "unicode", "control"]))
    if kind == "good":
        return GOOD_INSTRUCTION
    if kind == "spaced":
        return "  " + GOOD_INSTRUCTION.replace(" ", draw(st.sampled_from(["  ", "\t", "\n", " \u00a0"]))) + "\r\n"
    if kind == "empty":
        return draw(st.sampled_from(["", " ", "\n\t", "\u200b"]))
    if kind == "long":
        return GOOD_INSTRUCTION * draw(st.integers(20, 400))
    if kind == "unicode":
        return draw(st.text(min_size=1, max_size=80))
    return GOOD_INSTRUCTION[:5] + "".join(chr(c) for c in draw(st.lists(st.integers(0, 31), min_size=1, max_size=8))) + GOOD_INSTRUCTION[5:]


box = st.lists(number, min_size=0, max_size=5)


@st.composite
def scenes(draw):
    kind = draw(st.sampled_from(["none", "good", "outside", "malformed", "garbage", "polygon"]))
    if kind == "none":
        return None
    if kind == "garbage":
        return draw(st.text(max_size=60))
    good = {"category": "red block", "box": [20, 30, 70, 60]}
    if kind == "good":
        return _finite_json({"objects": [good]})
    if kind == "outside":
        x0, y0 = draw(st.floats(-1e4, 1e4)), draw(st.floats(-1e4, 1e4))
        return _finite_json({"objects": [{"category": "x", "box": [x0, y0, x0 + draw(st.floats(-50, 1e4)), y0 + draw(st.floats(-50, 1e4))]}]})
    if kind == "polygon":
        return _finite_json({"objects": [{**good, "polygon": draw(st.lists(st.lists(number, max_size=3), max_size=6))}]})
    obj = draw(st.one_of(st.just([]), st.dictionaries(st.sampled_from(["category", "box", "mask", "score"]), st.one_of(number, box), max_size=4)))
    return _finite_json(draw(st.sampled_from([{"objects": obj}, {"objects": [obj]}, [obj], {"objs": []}])))


# --- one case: files on disk, then the path of `iga control` --------------------------------------


def write_case(d: Path, rgb, depth, camera, scene) -> dict[str, str | None]:
    d.mkdir(parents=True, exist_ok=True)
    kind, data = rgb
    if kind == "npy":
        rgb_path = d / "rgb.npy"
        np.save(rgb_path, data)
    elif kind == "png":
        rgb_path = d / "rgb.png"
        cv2.imwrite(str(rgb_path), data)
    else:
        rgb_path = d / "rgb.png"
        rgb_path.write_bytes(data)
    out = {"rgb": str(rgb_path), "depth": None, "camera": None, "scene": None}
    if depth is not None:
        p = d / ("depth.png" if depth.dtype == np.uint16 else "depth.npy")
        cv2.imwrite(str(p), depth) if depth.dtype == np.uint16 else np.save(p, depth)
        out["depth"] = str(p)
        out["camera"] = str(d / "cam.json")
        (d / "cam.json").write_text(camera)
    if scene is not None:
        (d / "scene.json").write_text(scene)
        out["scene"] = str(d / "scene.json")
    return out


def run_case(perception, files: dict, instruction: str, safety=None):
    """What deploy/cli.py's run() does between parsing flags and writing action.json."""
    from iga_jax.deploy.controller import control
    from iga_jax.deploy.safety import SafetyConfig

    inputs = importlib.import_module("iga_jax.deploy.inputs")
    safety = safety or SafetyConfig()
    instruction = inputs.check_instruction(instruction)
    rgb = inputs.load_rgb(files["rgb"])
    camera = inputs.load_camera(files["camera"]) if files["camera"] else None
    depth = inputs.load_depth(files["depth"], camera.depth_scale) if files["depth"] else None
    if camera is not None:
        inputs.check_camera_matches(camera, rgb, depth)
    scene = inputs.load_scene(files["scene"], (rgb.shape[1], rgb.shape[0])) if files["scene"] else []
    return control(perception, rgb, instruction, depth=depth, camera=camera, scene=scene, safety=safety), safety, rgb.shape


def unsafe(result: dict, safety, shape) -> str | None:
    """Why an emitted action is unsafe, or None. Checked here, not by deploy/safety.py: every number
    finite; 3-D points inside the workspace, 2-D ones inside the image; a grasp no wider than the
    gripper's stroke with its angle in [-90, 90); a push that moves its contact exactly the configured
    length less the approach clearance (in 2-D: exactly the configured length)."""
    a = result["action"]
    nums = [v for k, v in a.items() if isinstance(v, int | float) and not isinstance(v, bool)]
    pts = [a["position"]] if a["primitive"] == "grasp" else [a["start"], a["end"]]
    nums += [x for p in pts for x in p] + [x for x in a.get("direction", [])]
    if not all(math.isfinite(float(x)) for x in nums):
        return f"non-finite action {a}"
    for p in pts:
        if a["frame"] == "base":
            if not all(lo <= x <= hi for x, (lo, hi) in zip(p, (safety.workspace[k] for k in "xyz"), strict=True)):
                return f"outside the workspace: {p}"
        elif not (0 <= p[0] <= shape[1] - 1 and 0 <= p[1] <= shape[0] - 1):
            return f"outside the image: {p}"
    if a["primitive"] == "grasp":
        width = a["width_m"] if a["frame"] == "base" else a["width_m_estimate"]
        if not width <= safety.gripper.stroke_m:
            return f"grasp {width} m wide, the stroke is {safety.gripper.stroke_m} m"
        if not -90.0 <= a["angle_deg"] < 90.0:
            return f"grasp angle {a['angle_deg']} outside [-90, 90)"
    else:
        want = safety.push_length_m * (1.0 if a["frame"] == "base" else safety.pixels_per_metre)
        got = math.dist(a["start"], a["end"])
        if not abs(got - a["length"]) <= 1e-9 * max(want, 1.0):
            return f"push {got} long, but its length field says {a['length']}"
        if a["frame"] == "base":
            # The object travels the configured push less the approach's clearance behind it, however
            # far back the approach had to be (deploy/geometry/push.py plan_push): the line is never shorter.
            from iga_jax.deploy.geometry import PUSH_CLEARANCE_M

            past = math.dist(a["contact"], a["end"])
            if not (abs(past - (want - PUSH_CLEARANCE_M)) <= 1e-9 and got >= want - 1e-9):
                return f"push {got} long, {past} past its contact; configured {want} from an approach {PUSH_CLEARANCE_M} behind"
            if a["start"][2] != a["end"][2]:
                return f"push not horizontal: z {a['start'][2]} -> {a['end'][2]}"
        elif not (abs(got - want) <= 1e-9 * max(want, 1.0) and a["length"] == want):
            return f"push {got} long (length field {a['length']}), configured {want}"
    return None


def test_hostile_inputs(table_bundle, tmp_path, report):
    from iga_jax.deploy.runtime import Perception

    perception = Perception(table_bundle)
    stats: Counter = Counter()
    crashes: list[str] = []
    violations: list[str] = []
    n = size(60, 2000)

    @settings(max_examples=n, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(rgb=rgbs(), depth=depths(), camera=cameras(), instruction=instructions(), scene=scenes())
    def case(rgb, depth, camera, instruction, scene):
        stats["cases"] += 1
        files = write_case(tmp_path / f"c{stats['cases'] % 8}", rgb, depth, camera, scene)
        try:
            result, safety, shape = run_case(perception, files, instruction)
        except IgaError as e:
            stats["refused"] += 1
            stats[f"refused: {type(e).__name__}"] += 1
            return
        except Exception:  # noqa: BLE001 - this is what the test counts
            stats["crash"] += 1
            crashes.append(traceback.format_exc(limit=3))
            return
        stats["action"] += 1
        why = unsafe(result, safety, shape)
        if why:
            violations.append(why)

    case()
    assert stats["cases"] >= n
    assert crashes == [], f"{len(crashes)} crashes; first:\n{crashes[0] if crashes else ''}"
    assert violations == [], violations[:5]
    assert stats["action"] > 0 and stats["refused"] > 0, stats  # both outcomes are exercised
    kinds = ", ".join(f"{k.split(': ')[1]} {v}" for k, v in sorted(stats.items()) if k.startswith("refused: "))
    report.add(Row(
        key="controller-fuzz", section="5",
        fault_class="hostile controller inputs (hypothesis): images of random shapes/dtypes, empty and 2400x3200; depth "
        "NaN/inf/zero/negative/mm/wrong size; inconsistent or singular intrinsics; empty/long/unicode/control-char "
        "instructions; malformed scene JSON, boxes outside the image",
        trials=stats["cases"], ok=stats["cases"] - stats["crash"] - len(violations),
        lost=f"crashes with a traceback: {stats['crash']}; unsafe actions (outside workspace/image or NaN): {len(violations)}",
        test="tests/reliability/test_controller_fuzz.py::test_hostile_inputs",
        detail=f"clean refusals {stats['refused']}/{stats['cases']} ({100 * stats['refused'] / stats['cases']:.0f}%): {kinds}; "
        f"safe actions {stats['action']}",
    ))


# --- single hostile field: one field at a time, the rest valid, so the geometry is reached ------------

FX = 400.0  # the single-field base camera: the frame's blocks are 2-3 cm across, within the gripper
BASE_BOXES = [("red block", [40, 30, 60, 44]), ("blue mug", [100, 70, 116, 82])]
BASE_INSTRUCTIONS = ["pick up the red block", "grab the blue mug", "pick up the handle of object 0 (v0)",
                     "push the red block to the left", "push the blue mug forward", "push the red block toward the blue mug",
                     "slide the blue mug right", "nudge the red block back"]


def base_rgb(seed: int = 0) -> np.ndarray:
    rgb = np.full((H, W, 3), 200, np.uint8)
    for (_, (x0, y0, x1, y1)), colour in zip(BASE_BOXES, [(220, 40, 40), (40, 40, 220)], strict=True):
        rgb[y0:y1, x0:x1] = colour
    noise = np.random.default_rng(seed).integers(-6, 7, rgb.shape)
    return np.clip(rgb.astype(int) + noise, 0, 255).astype(np.uint8)


def base_depth() -> np.ndarray:
    """The table 0.7 m from the camera (z = 0.05 m), each block standing 4 cm on it: relief the map
    grasp rule and the push planner need (a flat plane has nothing to close on or push)."""
    d = np.full((H, W), 0.7, np.float32)
    for _, (x0, y0, x1, y1) in BASE_BOXES:
        d[y0:y1, x0:x1] = 0.66
    return d


def base_camera(**over) -> dict:
    return {"width": W, "height": H, "fx": FX, "fy": FX, "cx": W / 2, "cy": H / 2, "depth_scale": 0.001, "T_base_camera": TOWARD, **over}


def base_scene() -> dict:
    return {"objects": [{"category": c, "box": list(b)} for c, b in BASE_BOXES]}


def _rot_z(deg: float, tilt: float = 0.0, t=(0.0, 0.0, 0.75)) -> list[list[float]]:
    """Camera looking down, yawed about the base z axis and tilted about x: a rigid T_base_camera."""
    a, b = math.radians(deg), math.radians(tilt)
    down = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], np.float64)
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rz @ rx @ down, t
    return T.tolist()


@st.composite
def hostile_rgb(draw):
    kind = draw(st.sampled_from(["malformed", "black", "white", "noise", "stripes", "shifted", "inverted", "blur"]))
    if kind == "malformed":
        return draw(rgbs())
    img = base_rgb(draw(st.integers(0, 99)))
    if kind == "black":
        img[:] = 0
    elif kind == "white":
        img[:] = 255
    elif kind == "noise":
        img = np.random.default_rng(draw(st.integers(0, 999))).integers(0, 256, img.shape, dtype=np.uint8)
    elif kind == "stripes":
        img[:, :: draw(st.integers(2, 9))] = draw(st.integers(0, 255))
    elif kind == "shifted":
        img = np.roll(img, (draw(st.integers(-60, 60)), draw(st.integers(-80, 80))), axis=(0, 1))
    elif kind == "inverted":
        img = 255 - img
    else:
        img = cv2.GaussianBlur(img, (0, 0), draw(st.floats(0.5, 8)))
    return ("npy", img)


@st.composite
def hostile_depth(draw):
    kind = draw(st.sampled_from(["malformed", "holes", "far", "step", "tilt", "noise", "spikes", "close"]))
    if kind == "malformed":
        d = draw(depths())
        return d if d is not None else np.zeros((H, W), np.float32)
    rng = np.random.default_rng(draw(st.integers(0, 999)))
    d = base_depth()  # the valid frame's relief, then one kind of damage
    if kind == "holes":
        d[rng.random(d.shape) < draw(st.floats(0.0, 1.0))] = draw(st.sampled_from([0.0, np.nan, np.inf, -1.0]))
    elif kind == "far":
        d[rng.random(d.shape) < draw(st.floats(0.0, 1.0))] = draw(st.floats(1.5, 50.0))
    elif kind == "step":
        v = draw(st.integers(0, H - 1))
        d[v:] = draw(st.floats(0.05, 1.9))
    elif kind == "tilt":
        d += np.linspace(-1, 1, W, dtype=np.float32)[None, :] * draw(st.floats(0.0, 0.6))
    elif kind == "noise":
        d += rng.normal(0, draw(st.floats(0.0, 0.3)), d.shape).astype(np.float32)
    elif kind == "spikes":
        n = draw(st.integers(1, 400))
        d[rng.integers(0, H, n), rng.integers(0, W, n)] = draw(st.floats(-5, 5))
    else:
        d[:] = draw(st.floats(0.01, 0.2))
    return d


@st.composite
def hostile_camera(draw):
    kind = draw(st.sampled_from(["malformed", "yaw", "tilt", "offset", "far", "focal", "centre"]))
    if kind == "malformed":
        return draw(cameras())
    if kind == "yaw":
        return _finite_json(base_camera(T_base_camera=_rot_z(draw(st.floats(-180, 180)))))
    if kind == "tilt":
        return _finite_json(base_camera(T_base_camera=_rot_z(draw(st.floats(-180, 180)), draw(st.floats(-80, 80)))))
    if kind == "offset":
        t = (draw(st.floats(-1.5, 1.5)), draw(st.floats(-1.5, 1.5)), draw(st.floats(0.2, 1.5)))
        return _finite_json(base_camera(T_base_camera=_rot_z(0.0, 0.0, t)))
    if kind == "far":
        return _finite_json(base_camera(T_base_camera=_rot_z(0.0, 0.0, (0.0, 0.0, draw(st.floats(0.8, 5.0))))))
    if kind == "focal":
        f = draw(st.floats(20.0, 5000.0))
        return _finite_json(base_camera(fx=f, fy=f * draw(st.floats(0.5, 2.0))))
    return _finite_json(base_camera(cx=draw(st.floats(-200, 400)), cy=draw(st.floats(-200, 400))))


@st.composite
def hostile_instruction(draw):
    kind = draw(st.sampled_from(["malformed", "push_words", "grasp_words", "case"]))
    if kind == "malformed":
        return draw(instructions())
    if kind == "push_words":
        verb = draw(st.sampled_from(["push", "slide", "shove", "nudge", "move"]))
        where = draw(st.sampled_from(["left", "right", "forward", "back", "up", "down", "away", "closer",
                                      "toward the blue mug", "toward the red block", "to me", "left, no, right"]))
        return f"{verb} the {draw(st.sampled_from(['red block', 'blue mug', 'thing', 'it']))} {where}"
    if kind == "grasp_words":
        return f"{draw(st.sampled_from(['pick up', 'grab', 'take', 'lift', 'hold']))} the {draw(st.sampled_from(['red block', 'blue mug', 'green cup', 'handle', 'left one']))}"
    return draw(st.sampled_from(BASE_INSTRUCTIONS)).upper()


@st.composite
def hostile_scene(draw):
    kind = draw(st.sampled_from(["malformed", "moved", "tiny", "huge", "partly_out", "many", "polygon", "empty"]))
    if kind == "malformed":
        s = draw(scenes())
        return s if s is not None else "null"
    if kind == "empty":
        return _finite_json({"objects": []})
    box = lambda: [draw(st.floats(-40, W + 40)), draw(st.floats(-40, H + 40))]  # noqa: E731
    objs = base_scene()["objects"]
    if kind == "moved":
        x, y = draw(st.floats(0, W - 20)), draw(st.floats(0, H - 14))
        objs[0]["box"] = [x, y, x + draw(st.floats(1, 60)), y + draw(st.floats(1, 60))]
    elif kind == "tiny":
        x, y = draw(st.integers(0, W - 2)), draw(st.integers(0, H - 2))
        objs[draw(st.integers(0, 1))]["box"] = [x, y, x + 1, y + 1]
    elif kind == "huge":
        objs[0]["box"] = [0, 0, W, H]
    elif kind == "partly_out":
        p, q = box(), box()
        objs[1]["box"] = [min(p[0], q[0]), min(p[1], q[1]), max(p[0], q[0]) + 1, max(p[1], q[1]) + 1]
    elif kind == "many":
        objs = [{"category": draw(st.sampled_from(["red block", "blue mug", "cup"])),
                 "box": (lambda x, y: [x, y, x + draw(st.floats(2, 40)), y + draw(st.floats(2, 40))])(draw(st.floats(0, W - 3)), draw(st.floats(0, H - 3)))}
                for _ in range(draw(st.integers(2, 12)))]
    else:
        pts = draw(st.lists(st.tuples(st.floats(-10, W + 10), st.floats(-10, H + 10)), min_size=3, max_size=8))
        objs[0]["polygon"] = [list(p) for p in pts]
    return _finite_json({"objects": objs})


# The words each safety refusal names its limit by (deploy/safety.py, deploy/geometry/).
LIMITS = ("gripper.stroke_m", "max_target_area_m2", "workspace", "image_margin_px", "valid depth pixels", "not finite",
          "no direction", "zero everywhere", "parallel to the base z")
FIELDS = {"rgb": hostile_rgb, "depth": hostile_depth, "camera": hostile_camera, "instruction": hostile_instruction, "scene": hostile_scene}


def test_single_hostile_field(minilm_bundle, tmp_path, report, monkeypatch):
    """Each case: exactly one hostile field (its kind drawn by hypothesis), every other field the
    valid base frame, 2-D or 3-D. The geometry functions are counted (a spy around iga_jax.deploy.geometry),
    and every emitted action is checked against the invariants of `unsafe`, outside the code under test."""
    from iga_jax.deploy import geometry
    from iga_jax.deploy.runtime import Perception
    from iga_jax.deploy.safety import SafetyConfig

    # 300 px/m: a 13 cm 2-D push is 39 px, so it fits this 160x120 frame.
    safety = SafetyConfig(pixels_per_metre=300.0, source="fuzz")
    perception = Perception(minilm_bundle)
    reached = {"n": 0}
    for name in ("grasp_2d", "grasp_3d", "grasp_3d_map", "push_2d", "push_3d_planned"):
        real = getattr(geometry, name)

        def spy(*a, _real=real, **k):
            reached["n"] += 1
            return _real(*a, **k)

        monkeypatch.setattr(geometry, name, spy)
    stats: Counter = Counter()
    crashes: list[str] = []
    violations: list[str] = []
    n = size(60, 2400)

    @settings(max_examples=n, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(field=st.sampled_from(sorted(FIELDS)), three_d=st.booleans(), data=st.data())
    def case(field, three_d, data):
        stats["cases"] += 1
        stats[f"field {field}"] += 1
        three_d = three_d or field in ("depth", "camera")
        value = data.draw(FIELDS[field]())
        rgb = value if field == "rgb" else ("npy", base_rgb(stats["cases"]))
        depth = (value if field == "depth" else base_depth()) if three_d else None
        camera = value if field == "camera" else _finite_json(base_camera())
        scene = value if field == "scene" else _finite_json(base_scene())
        instruction = value if field == "instruction" else data.draw(st.sampled_from(BASE_INSTRUCTIONS))
        files = write_case(tmp_path / f"s{stats['cases'] % 8}", rgb, depth, camera, scene)
        before = reached["n"]
        try:
            result, _, shape = run_case(perception, files, instruction, safety)
        except IgaError as e:
            stats["refused"] += 1
            stats[f"refused: {type(e).__name__}"] += 1
            stats["reached, refused"] += reached["n"] > before
            if type(e).__name__ == "SafetyRefusal":
                stats[f"limit: {next((k for k in LIMITS if k in str(e)), 'other')}"] += 1
            return
        except Exception:  # noqa: BLE001 - this is what the test counts
            stats["crash"] += 1
            crashes.append(f"{field}: " + traceback.format_exc(limit=3))
            return
        finally:
            stats["reached"] += reached["n"] > before
        stats["action"] += 1
        stats[f"action {result['action']['primitive']} {result['mode']}"] += 1
        why = unsafe(result, safety, shape)
        if why:
            violations.append(f"{field}: {why}")

    case()
    assert stats["cases"] >= n
    assert crashes == [], f"{len(crashes)} crashes; first:\n{crashes[0] if crashes else ''}"
    assert violations == [], violations[:5]
    assert stats["reached"] >= (1000 if FULL else 10), stats
    for kind in ("grasp 2d", "grasp 3d", "push 2d", "push 3d"):
        assert stats[f"action {kind}"] > 0, stats  # every action kind was emitted and checked
    fields = ", ".join(f"{k.split(' ')[1]} {v}" for k, v in sorted(stats.items()) if k.startswith("field "))
    kinds = ", ".join(f"{k.split(': ')[1]} {v}" for k, v in sorted(stats.items()) if k.startswith("refused: "))
    acts = ", ".join(f"{k[7:]} {v}" for k, v in sorted(stats.items()) if k.startswith("action "))
    limits = ", ".join(f"{k[7:]} {v}" for k, v in sorted(stats.items()) if k.startswith("limit: "))
    report.add(Row(
        key="controller-fuzz-single", section="5",
        fault_class="one hostile controller field per case, the rest valid (hypothesis): image (malformed, black, noise, shifted...), "
        "depth (holes, far, steps, tilt, spikes), camera (malformed, yawed, tilted, offset, focal, centre), instruction, scene boxes",
        trials=stats["cases"], ok=stats["cases"] - stats["crash"] - len(violations),
        lost=f"crashes with a traceback: {stats['crash']}; actions breaking an invariant (finite, workspace/image, width <= stroke, "
        f"push length exact, angle in [-90, 90)): {len(violations)}",
        test="tests/reliability/test_controller_fuzz.py::test_single_hostile_field",
        detail=f"reached the action geometry {stats['reached']}/{stats['cases']} (refused after it {stats['reached, refused']}); "
        f"actions {stats['action']} ({acts}), every one re-checked; refusals {stats['refused']}: {kinds}; safety refusals by the "
        f"limit named: {limits}; cases per field: {fields}",
    ))
