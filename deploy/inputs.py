"""Reading and checking the controller's inputs: RGB, depth, camera, scene and instruction.

Each check raises the IgaError subclass of its input (ImageError 10, DepthError 11,
InstructionError 12, CameraError 13) with one line that names the file and what was expected.

Camera file (CAM.json), as written by `iga_jax.deploy.cameras` or by hand:
    {"width": 640, "height": 480, "fx": 605.1, "fy": 604.8, "cx": 319.5, "cy": 239.5,
     "depth_scale": 0.001,                       metres per unit of an integer depth PNG
     "T_base_camera": [[...4x4...]]              camera-to-base extrinsics, or
     "extrinsics": "handeye.json"}               a file from `iga calibrate handeye` (relative to CAM.json)

Scene file (SCENE.json), from any external detector or the simulator:
    {"objects": [{"category": "mug", "box": [x0, y0, x1, y1], "score": 0.9,
                  "mask": "mug_mask.png" | "polygon": [[u, v], ...]}]}
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax import io
from iga_jax.deploy.geometry import Intrinsics
from iga_jax.errors import CameraError, DepthError, ImageError, InstructionError

MAX_INSTRUCTION_CHARS = 500  # far above any real command; longer text is a pasted log, not an instruction
MAX_DEPTH_PLAUSIBLE_M = 20.0  # no RGB-D camera in use reads beyond this: a median above it is a unit error
MIN_DEPTH_PLAUSIBLE_M = 0.05


def _read(path: str | Path, what: str, error: type) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise error(f"{what} {p}: no such file")
    if p.suffix.lower() == ".npy":
        try:
            return np.load(p, allow_pickle=False)
        except ValueError as e:
            raise error(f"{what} {p}: not a plain .npy array ({e})") from None
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise error(f"{what} {p}: not an image OpenCV can read")
    return img


def check_rgb(img: np.ndarray, where: str = "rgb") -> np.ndarray:
    if img.dtype != np.uint8:
        raise ImageError(f"{where}: expected 8-bit colour (uint8), found {img.dtype}")
    if img.ndim != 3 or img.shape[2] != 3:
        shape = "grayscale" if img.ndim == 2 else f"{img.shape[2] if img.ndim == 3 else img.ndim}-channel"
        raise ImageError(f"{where}: expected 3 colour channels [H, W, 3], found {shape} {img.shape}")
    if min(img.shape[:2]) < 8:
        raise ImageError(f"{where}: image {img.shape[1]}x{img.shape[0]} is too small")
    return np.ascontiguousarray(img)


def load_rgb(path: str | Path) -> np.ndarray:
    """uint8 [H, W, 3] in RGB order (OpenCV reads BGR; .npy files are taken as RGB)."""
    img = _read(path, "rgb image", ImageError)
    img = check_rgb(img, f"rgb image {path}")
    return img if Path(path).suffix.lower() == ".npy" else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def depth_to_metres(raw: np.ndarray, depth_scale: float | None, where: str) -> np.ndarray:
    """Integer depth (x depth_scale) or float depth in metres -> float32 metres, checked for units.

    Zeros are "no reading" and stay zero; NaN/inf are refused outright only when nothing
    else is valid, otherwise they are treated as holes (RealSense float output uses 0, sims may use inf).
    """
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2:
        raise DepthError(f"{where}: expected a single-channel depth image [H, W], found shape {raw.shape}")
    if np.issubdtype(raw.dtype, np.integer):
        if depth_scale is None:
            raise DepthError(f"{where}: integer depth needs depth_scale (metres per unit) in the camera file")
        d = raw.astype(np.float32) * np.float32(depth_scale)
    elif np.issubdtype(raw.dtype, np.floating):
        d = raw.astype(np.float32)
    else:
        raise DepthError(f"{where}: unsupported depth dtype {raw.dtype}")
    finite = np.isfinite(d)
    valid = finite & (d > 0)
    if not finite.any():
        raise DepthError(f"{where}: every depth value is NaN or infinite")
    if not valid.any():
        raise DepthError(f"{where}: every depth value is zero or negative (no readings)")
    med = float(np.median(d[valid]))
    if med > MAX_DEPTH_PLAUSIBLE_M:
        raise DepthError(
            f"{where}: median depth {med:.1f} m is implausible; the depth looks like millimetres "
            "(set depth_scale 0.001 in the camera file, or give metres)"
        )
    if med < MIN_DEPTH_PLAUSIBLE_M:
        raise DepthError(f"{where}: median depth {med:.4f} m is implausible; check depth_scale (metres per unit)")
    return np.where(valid, d, 0.0).astype(np.float32)


def load_depth(path: str | Path, depth_scale: float | None) -> np.ndarray:
    return depth_to_metres(_read(path, "depth image", DepthError), depth_scale, f"depth image {path}")


@dataclasses.dataclass(frozen=True)
class Camera:
    intrinsics: Intrinsics
    T_base_camera: np.ndarray  # [4, 4]
    depth_scale: float | None
    source: str


def _matrix(value: Any, where: str) -> np.ndarray:
    try:
        T = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: expected a 4x4 matrix of numbers") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise CameraError(f"{where}: expected a finite 4x4 matrix, found shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or not np.allclose(T[3], [0, 0, 0, 1]) or np.linalg.det(R) < 0:
        raise CameraError(f"{where}: not a rigid transform (rotation not orthonormal, or last row not [0 0 0 1])")
    return T


def load_camera(path: str | Path) -> Camera:
    p = Path(path)
    return parse_camera(io.read_json(p, CameraError, name=f"camera file {p}", expect=dict), f"camera file {p}", p.parent, str(p))


def parse_camera(raw: dict, where: str, base: Path | None, name: str = "") -> Camera:
    """A CAM.json object. `base`: the folder an "extrinsics" file name is relative to; None (a camera
    sent in a request) refuses a file reference: a request never makes the server read a file."""
    if not isinstance(raw, dict):
        raise CameraError(f"{where}: expected a JSON object, found {type(raw).__name__}")
    for key in ("width", "height", "fx", "fy", "cx", "cy"):
        v = raw.get(key)
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
            raise CameraError(f"{where}: {key}: expected a positive number, found {v!r}")
    K = Intrinsics(int(raw["width"]), int(raw["height"]), float(raw["fx"]), float(raw["fy"]), float(raw["cx"]), float(raw["cy"]))
    if "T_base_camera" in raw:
        T = _matrix(raw["T_base_camera"], f"{where}: T_base_camera")
    elif "extrinsics" in raw and base is None:
        raise CameraError(f"{where}: extrinsics names a file; give T_base_camera (4x4) inline instead")
    elif "extrinsics" in raw:
        ext = (base / str(raw["extrinsics"])).resolve()
        try:
            T = _matrix(json.loads(ext.read_text())["T_base_camera"], f"extrinsics file {ext}: T_base_camera")
        except FileNotFoundError:
            raise CameraError(f"{where}: extrinsics file {ext} does not exist") from None
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise CameraError(f"extrinsics file {ext}: expected JSON with T_base_camera ({e})") from None
    else:
        raise CameraError(f"{where}: no T_base_camera or extrinsics (run 'iga calibrate handeye' first)")
    scale = raw.get("depth_scale")
    if scale is not None and (not isinstance(scale, int | float) or not scale > 0):
        raise CameraError(f"{where}: depth_scale: expected a positive number, found {scale!r}")
    return Camera(K, T, None if scale is None else float(scale), name)


def camera_json(cam: Camera) -> dict:
    """`cam` as a CAM.json object (T_base_camera inline): what parse_camera reads back."""
    K = cam.intrinsics
    out = {"width": K.width, "height": K.height, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy,
           "T_base_camera": np.asarray(cam.T_base_camera, np.float64).tolist()}
    if cam.depth_scale is not None:
        out["depth_scale"] = cam.depth_scale
    return out


def check_camera_matches(cam: Camera, rgb: np.ndarray, depth: np.ndarray | None) -> None:
    h, w = rgb.shape[:2]
    K = cam.intrinsics
    if (K.width, K.height) != (w, h):
        raise CameraError(
            f"camera file {cam.source}: intrinsics are for {K.width}x{K.height}, the rgb image is {w}x{h} "
            "(scale fx, fy, cx, cy with the image, or use the matching stream)"
        )
    if not (0 <= K.cx < w and 0 <= K.cy < h):
        raise CameraError(f"camera file {cam.source}: principal point ({K.cx}, {K.cy}) is outside the {w}x{h} image")
    if depth is not None and depth.shape != (h, w):
        raise DepthError(f"depth image is {depth.shape[1]}x{depth.shape[0]}, the rgb image is {w}x{h} (align depth to colour)")


def check_instruction(text: str) -> str:
    """Whitespace-normalised instruction; refuses empty and over-long ones."""
    if text is None or not str(text).strip():
        raise InstructionError("the instruction is empty")
    s = " ".join(str(text).split())
    if len(s) > MAX_INSTRUCTION_CHARS:
        raise InstructionError(f"the instruction has {len(s)} characters, at most {MAX_INSTRUCTION_CHARS} are accepted")
    return s


@dataclasses.dataclass
class SceneObject:
    category: str
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 pixels
    mask: np.ndarray  # bool [H, W]
    score: float | None = None


def load_scene(path: str | Path, image_size: tuple[int, int]) -> list[SceneObject]:
    """Detections from SCENE.json (`parse_scene`); mask files are relative to its folder."""
    p = Path(path)
    return parse_scene(io.read_json(p, ImageError, name=f"scene file {p}"), image_size, f"scene file {p}", p.parent)


def parse_scene(raw: Any, image_size: tuple[int, int], source: str, mask_dir: Path | None = None) -> list[SceneObject]:
    """Detections from a parsed scene document {"objects": [...]}; a box without mask or polygon becomes
    a box mask. Without `mask_dir` (a request over HTTP) a mask file is refused: it would name a file
    on the server."""
    w, h = image_size
    objs = raw.get("objects") if isinstance(raw, dict) else None
    if not isinstance(objs, list):
        raise ImageError(f"{source}: expected {{'objects': [...]}}")
    out = []
    for i, o in enumerate(objs):
        where = f"{source}: objects[{i}]"
        if not isinstance(o, dict) or not isinstance(o.get("category"), str):
            raise ImageError(f"{where}: expected an object with a 'category' string")
        box = o.get("box")
        if not (isinstance(box, list) and len(box) == 4 and all(isinstance(x, int | float) and math.isfinite(x) for x in box)):
            raise ImageError(f"{where}: box: expected [x0, y0, x1, y1], found {box!r}")
        x0, y0, x1, y1 = (float(x) for x in box)
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            raise ImageError(f"{where}: box {box} is not inside the {w}x{h} image")
        mask = np.zeros((h, w), np.uint8)
        if "mask" in o:
            if mask_dir is None:
                raise ImageError(f"{where}: mask: a mask file is not accepted here; give a polygon or a box")
            mp = mask_dir / str(o["mask"])
            m = cv2.imread(str(mp), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise ImageError(f"{where}: mask {mp} cannot be read")
            if m.shape != (h, w):
                raise ImageError(f"{where}: mask {mp} is {m.shape[1]}x{m.shape[0]}, the image is {w}x{h}")
            mask = (m > 0).astype(np.uint8)
        elif "polygon" in o:
            try:  # ragged or non-numeric points (found by tests/reliability/test_controller_fuzz.py)
                poly = np.asarray(o["polygon"], np.float64)
            except (ValueError, TypeError):
                poly = np.zeros((0,))
            if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
                raise ImageError(f"{where}: polygon: expected [[u, v], ...] with at least 3 points of finite numbers")
            cv2.fillPoly(mask, [np.round(poly).astype(np.int32)], 1)
        else:
            mask[int(y0) : int(math.ceil(y1)), int(x0) : int(math.ceil(x1))] = 1
        if not mask.any():
            raise ImageError(f"{where}: the mask is empty")
        score = o.get("score")
        out.append(SceneObject(o["category"], (x0, y0, x1, y1), mask.astype(bool), None if score is None else float(score)))
    return out
