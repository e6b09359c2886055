"""`iga data validate`: a dataset folder against format v1 (schema, files, sizes, ids, non-empty maps).

Every problem is one line naming the file and field; the reader (data/dataset.py) trusts what
this accepts.
"""

from __future__ import annotations

import json
import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax.data.records import SCHEMA_PATH, load_json
from iga_jax.errors import DatasetError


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
        meta = load_json(top)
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
        raw = load_json(f)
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
