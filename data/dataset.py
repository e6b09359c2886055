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

The records are in data/records.py, the validator in data/validate.py; this module reads and
writes. Reading is streaming: `Dataset(path)` reads only dataset.json; each scene's JSON and images are
read when that scene is reached, so a dataset of any size iterates in constant memory. Images
are PNG read with OpenCV; nothing is ever pickled.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax import geometry, io
from iga_jax.data.records import (
    DEPTH_UNIT_M,
    FORMAT,
    SPLITS,
    VERSION,
    Camera,
    ObjectRecord,
    Sample,
    SceneRecord,
    TaskRecord,
    load_json,
)
from iga_jax.errors import DatasetError

# ---------------------------------------------------------------- PNG helpers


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


class Dataset:
    """A dataset folder in format v1. Cheap to open: only dataset.json is read."""

    def __init__(self, path: str | os.PathLike):
        self.root = Path(path).resolve()
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: not a directory")
        self.meta = load_json(self.root / "dataset.json")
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
        raw = load_json(d / "scene.json")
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


def claim_output(out: Path, args: dict[str, Any], overwrite: bool, command: str, args_file: str) -> None:
    """Make `out` the output folder of a resumable generator (`iga data synth`, `iga data augment`):
    an empty or new folder, or one this command wrote with the same arguments (resume); --overwrite
    empties it. Anything else is refused, naming the file. The arguments are recorded first."""
    f = out / args_file
    if out.exists() and any(out.iterdir()):
        if overwrite:
            shutil.rmtree(out)
        elif not f.is_file():
            raise DatasetError(f"{out}: exists and was not written by `{command}`; pass --overwrite to replace it")
        elif (old := json.loads(f.read_text())) != args:
            raise DatasetError(f"{f}: written with other arguments {old}; pass --overwrite, or the same arguments to resume")
    out.mkdir(parents=True, exist_ok=True)
    io.atomic_write_json(f, args)


def write_dataset_json(root: Path, splits: dict[str, list[str]], **meta: Any) -> None:
    """dataset.json last, once every scene it lists is complete. `camera_model` says how to read
    intrinsics, so it is written only when a scene has them."""
    doc: dict[str, Any] = {"format": FORMAT, "version": VERSION}
    if _any_intrinsics(Path(root) / "scenes", (sid for ids in splits.values() for sid in ids)):
        doc["camera_model"] = "pinhole"
    doc.update({"depth_unit_m": DEPTH_UNIT_M, "scenes_dir": "scenes", **meta})
    doc["splits"] = {s: list(splits.get(s, [])) for s in SPLITS if splits.get(s)}
    io.atomic_write_json(Path(root) / "dataset.json", doc)
