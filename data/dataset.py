"""Dataset format v1: a folder of scenes with exact labels (see docs/DATA.md).

    DATASET/
      dataset.json                     format, version, camera model, depth unit, splits
      scenes/<scene id>/
        scene.json                     camera, objects, tasks (schema: data/schema/dataset-v1.schema.json)
        rgb.png                        8-bit RGB
        depth.png                      optional 16-bit depth, `depth_unit_m` metres per unit (mm), 0 = none
        mask_<object id>.png           object mask (0 / 255)
        mask_<object id>_<part>.png    part masks
        affordance_<task id>.png       ground-truth affordance map (uint8 or uint16, any scale)
        sim.json                       optional: what the simulator needs to rebuild the scene

Reading is streaming: `Dataset(path)` reads only dataset.json; each scene's JSON and images are
read when that scene is reached, so a dataset of any size iterates in constant memory. Images
are PNG read with OpenCV; nothing is ever pickled.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax import geometry, io
from iga_jax.errors import DatasetError

FORMAT = "iga-dataset"
VERSION = 1
SPLITS = ("train", "val", "test")
SCHEMA_PATH = Path(__file__).with_name("schema") / "dataset-v1.schema.json"
DEPTH_UNIT_M = 0.001


# ---------------------------------------------------------------- records


@dataclasses.dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    cam_to_base: np.ndarray | None = None  # [4, 4], OpenCV camera axes -> robot base, metres

    @property
    def K(self) -> np.ndarray | None:
        if self.fx is None:
            return None
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @classmethod
    def from_json(cls, d: dict) -> Camera:
        c2b = d.get("cam_to_base")
        return cls(int(d["width"]), int(d["height"]), d.get("fx"), d.get("fy"), d.get("cx"), d.get("cy"), None if c2b is None else np.asarray(c2b, np.float64))

    def to_json(self) -> dict:
        out: dict[str, Any] = {"width": self.width, "height": self.height}
        if self.fx is not None:
            out.update(fx=float(self.fx), fy=float(self.fy), cx=float(self.cx), cy=float(self.cy))
        if self.cam_to_base is not None:
            out["cam_to_base"] = np.asarray(self.cam_to_base, float).tolist()
        return out


@dataclasses.dataclass(frozen=True)
class ObjectRecord:
    id: int
    category: str
    name: str
    mask_path: Path
    part_paths: dict[str, Path]
    model: str | None
    split: str | None
    bbox: list[int] | None
    obb: dict | None
    raw: dict


@dataclasses.dataclass(frozen=True)
class TaskRecord:
    id: str
    instruction: str
    action: str  # "grasp" | "push"
    target: int
    part: str | None
    affordance_path: Path
    goal: dict | None
    object_split: str
    instruction_split: str
    axis: dict | None
    raw: dict
    # What the task is for, beside the robot primitive `action`: the affordance's name (contain,
    # pound, cut, scoop, support, ..., or the grammar's intent in generated scenes); None if unlabeled.
    intent: str | None = None


@dataclasses.dataclass(frozen=True)
class SceneRecord:
    """One scene, with absolute paths; images are read only by the load_* methods."""

    id: str
    split: str
    dir: Path
    rgb_path: Path
    depth_path: Path | None
    camera: Camera
    objects: list[ObjectRecord]
    tasks: list[TaskRecord]
    sim_path: Path | None
    raw: dict

    def object(self, obj_id: int) -> ObjectRecord:
        for o in self.objects:
            if o.id == obj_id:
                return o
        raise DatasetError(f"{self.dir / 'scene.json'}: no object with id {obj_id}")

    def load_rgb(self) -> np.ndarray:
        """[H, W, 3] uint8 RGB."""
        return cv2.cvtColor(read_png(self.rgb_path, channels=3), cv2.COLOR_BGR2RGB)

    def load_depth(self, unit_m: float = DEPTH_UNIT_M) -> np.ndarray | None:
        """[H, W] float32 metres, 0 where there is no reading; None when the scene has no depth."""
        if self.depth_path is None:
            return None
        return read_png(self.depth_path, channels=1).astype(np.float32) * np.float32(unit_m)

    def load_mask(self, obj_id: int, part: str | None = None) -> np.ndarray:
        """[H, W] bool mask of an object, or of one of its parts."""
        o = self.object(obj_id)
        if part is None:
            return read_png(o.mask_path, channels=1) > 0
        if part not in o.part_paths:
            raise DatasetError(f"{self.dir / 'scene.json'}: object {obj_id} has no part {part!r} (parts: {sorted(o.part_paths)})")
        return read_png(o.part_paths[part], channels=1) > 0

    def load_affordance(self, task: TaskRecord | str) -> np.ndarray:
        """[H, W] float32 ground-truth map normalised to sum to 1."""
        t = task if isinstance(task, TaskRecord) else next(x for x in self.tasks if x.id == task)
        a = read_png(t.affordance_path, channels=1).astype(np.float32)
        s = float(a.sum())
        if s <= 0:
            raise DatasetError(f"{t.affordance_path}: affordance map of task {t.id} is empty")
        return a / np.float32(s)

    def load_region(self, task: TaskRecord) -> np.ndarray:
        """[H, W] bool region of a task: the instructed part's mask, or the map's support without one."""
        o = self.object(task.target)
        if task.part and task.part in o.part_paths:
            return self.load_mask(task.target, task.part)
        return read_png(task.affordance_path, channels=1) > 0

    def load_sim(self) -> dict | None:
        if self.sim_path is None:
            return None
        return json.loads(self.sim_path.read_text())


@dataclasses.dataclass(frozen=True)
class Sample:
    """One (image, instruction) training sample."""

    rgb: np.ndarray  # [H, W, 3] uint8
    instruction: str
    affordance: np.ndarray  # [H, W] float32, sums to 1
    region: np.ndarray  # [H, W] bool, the instructed part
    split: str  # train | val | test (the scene's split)
    object_split: str  # seen | unseen
    instruction_split: str  # seen | unseen
    action: str
    scene_id: str
    task_id: str
    sample_id: str  # "<scene id>/<task id>", unique in the dataset
    depth: np.ndarray | None = None  # [H, W] float32 metres, when asked for


# ---------------------------------------------------------------- PNG helpers


def read_png(path: Path, channels: int) -> np.ndarray:
    """uint8 or uint16 PNG as [H, W] (channels=1) or [H, W, 3] BGR; one-line errors."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: file missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"{path}: not a readable image")
    if channels == 1 and img.ndim == 3:
        img = img[..., 0] if img.shape[2] in (1, 2) else cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    if channels == 3:
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        elif img.shape[2] == 4:
            img = img[..., :3]
        if img.dtype != np.uint8:
            raise DatasetError(f"{path}: RGB image must be 8-bit, found {img.dtype}")
    return img


def encode_png(img: np.ndarray, *, rgb: bool = False, smooth: bool | None = None) -> bytes:
    """PNG bytes of a uint8/uint16 [H, W] or RGB [H, W, 3] array (deterministic).

    Photos and depth (`smooth`, default for 3 channels) use the UP filter at level 3; masks and
    maps, mostly zeros, use no filter at level 1, which encodes twice as fast at the same size.
    """
    img = np.ascontiguousarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if rgb:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    smooth = img.ndim == 3 if smooth is None else smooth
    params = [cv2.IMWRITE_PNG_COMPRESSION, 3, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP] if smooth else [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:
        raise DatasetError(f"could not encode a PNG of shape {img.shape} {img.dtype}")
    return buf.tobytes()


def affordance_png(amap: np.ndarray) -> np.ndarray:
    """uint16 encoding of a non-negative map: the peak becomes 65535 (readers renormalise to sum 1)."""
    amap = np.asarray(amap, np.float64)
    peak = float(amap.max())
    if peak <= 0:
        raise DatasetError("affordance map is empty (all zero)")
    return np.round(amap / peak * 65535.0).astype(np.uint16)


def mask_to_affordance(mask: np.ndarray, sigma_frac: float = 0.35) -> np.ndarray:
    """The ground-truth affordance map derived from a part mask (docs/DATA.md, "Affordance maps").

    A = (G_sigma * M) . M, normalised to sum to 1, where M is the binary part mask, G_sigma a
    Gaussian of sigma = max(1 px, sigma_frac * sqrt(area / pi)) (a fraction of the radius of a disc
    of the part's area), and the product with M keeps all mass on the part. The map peaks deep
    inside the part and falls off towards its boundary, so its argmax is a safe contact point.
    """
    m = np.asarray(mask, bool)
    area = int(m.sum())
    if area == 0:
        raise DatasetError("cannot derive an affordance map from an empty mask")
    sigma = max(1.0, sigma_frac * float(np.sqrt(area / np.pi)))
    # Blur only the mask's bounding box: outside it M is zero, so with a zero border the values
    # inside M are the same as blurring the whole image, at a fraction of the cost.
    ys, xs = np.nonzero(m)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    crop = m[y0:y1, x0:x1]
    a = np.zeros(m.shape, np.float32)
    a[y0:y1, x0:x1] = cv2.GaussianBlur(crop.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_CONSTANT) * crop
    if a.sum() <= 0:  # a 1-px sliver can blur to nothing representable
        a = m.astype(np.float32)
    return (a / a.sum()).astype(np.float32)


def mask_boxes(mask: np.ndarray) -> tuple[list[int], dict]:
    """Axis-aligned [x0, y0, x1, y1] (exclusive) and oriented box of a non-empty mask (iga_jax.geometry)."""
    box = geometry.rotated_box(mask)
    return list(geometry.box_from_mask(mask)), {
        "center": list(box.center), "size": [box.long_len, box.short_len], "angle_deg": box.long_angle_deg, "corners": box.corners.tolist(),
    }


def mask_axis(mask: np.ndarray) -> tuple[list[float], float]:
    """Centre and major-axis angle of a mask (iga_jax.geometry.principal_axis)."""
    return geometry.principal_axis(mask)


# ---------------------------------------------------------------- reader


def _load_json(path: Path) -> Any:
    return io.read_json(path, DatasetError, missing="file missing")


class Dataset:
    """A dataset folder in format v1. Cheap to open: only dataset.json is read."""

    def __init__(self, path: str | os.PathLike):
        self.root = Path(path).resolve()
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: not a directory")
        self.meta = _load_json(self.root / "dataset.json")
        if not isinstance(self.meta, dict) or self.meta.get("format") != FORMAT:
            raise DatasetError(f"{self.root / 'dataset.json'}: format: expected {FORMAT!r}, found {self.meta.get('format') if isinstance(self.meta, dict) else type(self.meta).__name__!r}")
        if self.meta.get("version") != VERSION:
            raise DatasetError(f"{self.root / 'dataset.json'}: version: expected {VERSION}, found {self.meta.get('version')!r}")
        self.scenes_dir = self.root / self.meta.get("scenes_dir", "scenes")
        self.depth_unit_m = float(self.meta.get("depth_unit_m", DEPTH_UNIT_M))
        self._split_of = {sid: split for split, ids in self.meta.get("splits", {}).items() for sid in ids}

    def __len__(self) -> int:
        return len(self._split_of)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, scenes={len(self)})"

    def scene_ids(self, split: str | None = None) -> list[str]:
        if split is not None and split not in SPLITS:
            raise DatasetError(f"split: expected one of {SPLITS}, found {split!r}")
        return [sid for sid, s in self._split_of.items() if split is None or s == split]

    def scene(self, scene_id: str) -> SceneRecord:
        if scene_id not in self._split_of:
            raise DatasetError(f"{self.root}: no scene {scene_id!r}")
        d = self.scenes_dir / scene_id
        raw = _load_json(d / "scene.json")
        return _scene_record(raw, d, self._split_of[scene_id])

    def scenes(self, split: str | None = None) -> Iterator[SceneRecord]:
        """Scenes in dataset order, read one at a time."""
        for sid in self.scene_ids(split):
            yield self.scene(sid)

    def samples(self, split: str | None = None, *, with_depth: bool = False) -> Iterator[Sample]:
        """(rgb, instruction, affordance map, region mask, split, ids) for every task, streamed."""
        for sc in self.scenes(split):
            if not sc.tasks:
                continue
            rgb = sc.load_rgb()
            depth = sc.load_depth(self.depth_unit_m) if with_depth else None
            for t in sc.tasks:
                yield Sample(
                    rgb=rgb, instruction=t.instruction, affordance=sc.load_affordance(t), region=sc.load_region(t),
                    split=sc.split, object_split=t.object_split, instruction_split=t.instruction_split, action=t.action,
                    scene_id=sc.id, task_id=t.id, sample_id=f"{sc.id}/{t.id}", depth=depth,
                )

    def info(self) -> dict:
        """Counts without reading images."""
        tasks, objects, cats = 0, 0, set()
        by_tag: dict[str, int] = {}
        for sc in self.scenes():
            objects += len(sc.objects)
            cats.update(o.category for o in sc.objects)
            for t in sc.tasks:
                tasks += 1
                k = f"{sc.split}/{t.object_split}-object/{t.instruction_split}-instruction"
                by_tag[k] = by_tag.get(k, 0) + 1
        return {"path": str(self.root), "scenes": {s: len(self.scene_ids(s)) for s in SPLITS}, "objects": objects, "tasks": tasks, "categories": sorted(cats), "tasks_by_split": dict(sorted(by_tag.items()))}


def _scene_record(raw: dict, d: Path, split: str) -> SceneRecord:
    objects = [
        ObjectRecord(
            id=int(o["id"]), category=o["category"], name=o["name"], mask_path=d / o["mask"],
            part_paths={k: d / v for k, v in o.get("parts", {}).items()}, model=o.get("model"), split=o.get("split"),
            bbox=o.get("bbox"), obb=o.get("obb"), raw=o,
        )
        for o in raw["objects"]
    ]
    tasks = [
        TaskRecord(
            id=str(t["id"]), instruction=t["instruction"], action=t["action"], target=int(t["target"]), part=t.get("part"),
            affordance_path=d / t["affordance"], goal=t.get("goal"), object_split=t["split"]["object"],
            instruction_split=t["split"]["instruction"], axis=t.get("axis"), raw=t, intent=t.get("intent"),
        )
        for t in raw["tasks"]
    ]
    depth = raw.get("depth")
    return SceneRecord(
        id=raw["id"], split=split, dir=d, rgb_path=d / raw["rgb"], depth_path=None if depth is None else d / depth,
        camera=Camera.from_json(raw["camera"]), objects=objects, tasks=tasks,
        sim_path=(d / raw["sim"]) if raw.get("sim") else None, raw=raw,
    )


# ---------------------------------------------------------------- writer


def write_scene(scenes_dir: Path, scene: dict, images: dict[str, bytes], extra_json: dict[str, Any] | None = None) -> Path:
    """Write one scene folder atomically: files go to a hidden temporary folder that is renamed
    into place, so a killed writer leaves either a complete scene or none (and resume skips it)."""
    final = Path(scenes_dir) / scene["id"]
    with io.staged_dir(final) as tmp:
        for name, data in images.items():
            (tmp / name).write_bytes(data)
        for name, obj in (extra_json or {}).items():
            (tmp / name).write_text(json.dumps(obj, separators=(",", ":")) + "\n")
        (tmp / "scene.json").write_text(json.dumps(scene, indent=1) + "\n")
    return final


def _any_intrinsics(scenes_dir: Path, scene_ids: Iterator[str]) -> bool:
    for sid in scene_ids:
        p = scenes_dir / sid / "scene.json"
        if p.is_file() and json.loads(p.read_text()).get("camera", {}).get("fx") is not None:
            return True
    return False


def scene_complete(scenes_dir: Path, scene_id: str) -> bool:
    return (Path(scenes_dir) / scene_id / "scene.json").is_file()


def write_dataset_json(root: Path, splits: dict[str, list[str]], **meta: Any) -> None:
    """dataset.json last, once every scene it lists is complete. `camera_model` says how to read
    intrinsics, so it is written only when a scene has them."""
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION}
    if _any_intrinsics(Path(root) / "scenes", (sid for ids in splits.values() for sid in ids)):
        doc["camera_model"] = "pinhole"
    doc.update({"depth_unit_m": DEPTH_UNIT_M, "scenes_dir": "scenes", **meta})
    doc["splits"] = {s: list(splits.get(s, [])) for s in SPLITS if splits.get(s)}
    io.atomic_write_json(Path(root) / "dataset.json", doc)


# ---------------------------------------------------------------- validator


@lru_cache(maxsize=1)
def _validators():
    try:
        import jsonschema
    except ImportError:
        raise DatasetError("validation needs the jsonschema package: pip install -c constraints.txt -e '.[train]'") from None

    schema = json.loads(SCHEMA_PATH.read_text())
    scene_schema = {**schema["$defs"]["scene"], "$defs": schema["$defs"]}
    return jsonschema.Draft202012Validator(schema), jsonschema.Draft202012Validator(scene_schema)


def _where(err) -> str:
    path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err.absolute_path).lstrip(".")
    return path or "(top level)"


def _schema_problems(validator, doc: Any, file: Path) -> list[str]:
    return [f"{file}: {_where(e)}: {e.message}" for e in sorted(validator.iter_errors(doc), key=lambda e: list(map(str, e.absolute_path)))]


def _image_shape(path: Path) -> tuple[tuple[int, int] | None, str | None, str | None]:
    """(H, W), dtype name, problem."""
    if not path.is_file():
        return None, None, "file missing"
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None, None, "not a readable PNG"
    return img.shape[:2], str(img.dtype), None


def validate(path: str | os.PathLike, *, check_images: bool = True) -> list[str]:
    """Every problem of a dataset, each naming the file and the field. Empty list: valid."""
    root = Path(path)
    top = root / "dataset.json"
    try:
        meta = _load_json(top)
    except DatasetError as e:
        return [str(e)]
    ds_val, scene_val = _validators()
    problems = _schema_problems(ds_val, meta, top)
    if problems:
        return problems
    scenes_dir = root / meta.get("scenes_dir", "scenes")
    seen: dict[str, str] = {}
    for split, ids in meta["splits"].items():
        for i, sid in enumerate(ids):
            if sid in seen:
                problems.append(f"{top}: splits.{split}[{i}]: scene {sid!r} already listed in split {seen[sid]!r}")
            seen[sid] = split
    for sid, split in seen.items():
        problems += _validate_scene(scenes_dir / sid, sid, split, scene_val, check_images)
    return problems


_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def _validate_scene(d: Path, sid: str, split: str, scene_val, check_images: bool) -> list[str]:
    f = d / "scene.json"
    try:
        raw = _load_json(f)
    except DatasetError as e:
        return [str(e)]
    problems = _schema_problems(scene_val, raw, f)
    if problems:
        return problems
    if raw["id"] != sid:
        problems.append(f"{f}: id: expected {sid!r} (the folder name), found {raw['id']!r}")
    if raw["split"] != split:
        problems.append(f"{f}: split: dataset.json lists it under {split!r}, scene.json says {raw['split']!r}")
    cam = raw["camera"]
    hw = (cam["height"], cam["width"])

    def check(field: str, name: str, *, dtypes: tuple[str, ...] = ("uint8",), size: bool = True) -> np.ndarray | None:
        p = d / name
        if not check_images:
            if not p.is_file():
                problems.append(f"{p}: {field}: file missing")
            return None
        shape, dtype, err = _image_shape(p)
        if err:
            problems.append(f"{p}: {field}: {err}")
            return None
        if size and shape != hw:
            problems.append(f"{p}: {field}: size {shape[1]}x{shape[0]} does not match the camera's {hw[1]}x{hw[0]}")
        if dtype not in dtypes:
            problems.append(f"{p}: {field}: dtype {dtype}, expected one of {dtypes}")
        return cv2.imread(str(p), cv2.IMREAD_UNCHANGED)

    check("rgb", raw["rgb"])
    if raw.get("depth"):
        check("depth", raw["depth"], dtypes=("uint16",))
    if raw.get("sim") and not (d / raw["sim"]).is_file():
        problems.append(f"{d / raw['sim']}: sim: file missing")
    parts_of: dict[int, set[str]] = {}
    part_masks: dict[tuple[int, str], str] = {}
    for i, o in enumerate(raw["objects"]):
        if o["id"] in parts_of:
            problems.append(f"{f}: objects[{i}].id: duplicate object id {o['id']}")
        parts_of[o["id"]] = set(o["parts"])
        m = check(f"objects[{i}].mask", o["mask"])
        if m is not None and not m.any():
            problems.append(f"{d / o['mask']}: objects[{i}].mask: mask is empty (all zero)")
        for pname, pfile in o["parts"].items():
            if not _SAFE.match(pname):
                problems.append(f"{f}: objects[{i}].parts: part name {pname!r} is not a plain name")
            check(f"objects[{i}].parts.{pname}", pfile)
            part_masks[(o["id"], pname)] = pfile
    task_ids: set[str] = set()
    for i, t in enumerate(raw["tasks"]):
        where = f"tasks[{i}]"
        if t["id"] in task_ids:
            problems.append(f"{f}: {where}.id: duplicate task id {t['id']!r}")
        task_ids.add(t["id"])
        if t["target"] not in parts_of:
            problems.append(f"{f}: {where}.target: unknown object id {t['target']} (objects: {sorted(parts_of)})")
        elif t.get("part") and t["part"] not in parts_of[t["target"]] and parts_of[t["target"]]:
            problems.append(f"{f}: {where}.part: object {t['target']} has no part {t['part']!r} (parts: {sorted(parts_of[t['target']])})")
        goal = t.get("goal") or {}
        if goal.get("type") == "point" and "object" in goal and goal["object"] not in parts_of:
            problems.append(f"{f}: {where}.goal.object: unknown object id {goal['object']}")
        amap = check(f"{where}.affordance", t["affordance"], dtypes=("uint8", "uint16"))
        if amap is not None:
            if amap.ndim != 2:
                problems.append(f"{d / t['affordance']}: {where}.affordance: expected a single-channel map, found {amap.shape[2]} channels")
            elif not amap.any():
                problems.append(f"{d / t['affordance']}: {where}.affordance: map is empty (all zero)")
    return problems
