"""Dataset format v1's records: what a scene, its objects and its tasks hold (docs/DATA.md).

Plain frozen dataclasses with absolute paths; reading them from scene.json is data/dataset.py's,
checking a folder against the format is data/validate.py's.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax import io
from iga_jax.camera import Intrinsics
from iga_jax.errors import DatasetError

FORMAT = "iga-dataset"
VERSION = 1
SPLITS = ("train", "val", "test")
SCHEMA_PATH = Path(__file__).with_name("schema") / "dataset-v1.schema.json"
DEPTH_UNIT_M = 0.001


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
    def intrinsics(self) -> Intrinsics | None:
        """The pinhole model (iga_jax.camera, the controller's), None without intrinsics."""
        if self.fx is None:
            return None
        return Intrinsics(self.width, self.height, float(self.fx), float(self.fy), float(self.cx), float(self.cy))

    @property
    def K(self) -> np.ndarray | None:
        """The 3x3 camera matrix, None without intrinsics."""
        K = self.intrinsics
        return None if K is None else K.K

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


def load_json(path: Path) -> Any:
    """A dataset's JSON file (dataset.json, scene.json), or a one-line DatasetError naming it."""
    return io.read_json(path, DatasetError, missing="file missing")
