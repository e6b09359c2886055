# ruff: noqa: I001 - import order differs until the controller (issue 6) is in the tree
"""5. Hostile inputs to the controller: hypothesis throws malformed images, depth, intrinsics,
instructions and scene files at the `iga control` input path and the controller.

Each case writes its inputs to files and runs what `iga control` runs (deploy/cli.py): the
loaders of deploy/inputs.py, then deploy.controller.control on the exported tiny bundle. Outcomes:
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

pytest.importorskip("deploy.controller", reason="the controller (issue 6) is not in this tree yet")
hyp = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from iga_jax.errors import IgaError  # noqa: E402
from tests.reliability.report import Row, size  # noqa: E402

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


def run_case(perception, files: dict, instruction: str):
    """What deploy/cli.py's run() does between parsing flags and writing action.json."""
    from deploy.controller import control
    from deploy.safety import SafetyConfig

    inputs = importlib.import_module("deploy.inputs")
    safety = SafetyConfig()
    instruction = inputs.check_instruction(instruction)
    rgb = inputs.load_rgb(files["rgb"])
    camera = inputs.load_camera(files["camera"]) if files["camera"] else None
    depth = inputs.load_depth(files["depth"], camera.depth_scale) if files["depth"] else None
    if camera is not None:
        inputs.check_camera_matches(camera, rgb, depth)
    scene = inputs.load_scene(files["scene"], (rgb.shape[1], rgb.shape[0])) if files["scene"] else []
    return control(perception, rgb, instruction, depth=depth, camera=camera, scene=scene, safety=safety), safety, rgb.shape


def unsafe(result: dict, safety, shape) -> str | None:
    """Why an emitted action is unsafe (non-finite, outside the workspace or image), or None."""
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
    return None


def test_hostile_inputs(table_bundle, tmp_path, report):
    from deploy.runtime import Perception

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
