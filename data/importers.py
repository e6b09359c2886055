"""Importers for hand-labeled images: `iga data import --format folder|labelme SRC --out DIR`.

folder  SRC/labels.csv or SRC/labels.json: one row per (image, instruction) with columns
        image, instruction, action, affordance (a mask or map PNG); optional: object, category,
        part, mask (object mask PNG), depth (16-bit PNG, mm), goal (left|right|forward|backward
        or "u,v" pixels), split (train|val|test), object_split, instruction_split (seen|unseen).
labelme SRC/*.json LabelMe files whose polygon labels are "<object>/<part>" (a label without
        "/" is the whole object), and instructions in a sidecar: SRC/instructions.json (a list
        of {image, instruction, action, target, part, goal?, split?}) or <stem>.instructions.json.

Both: SRC/camera.json (fx, fy, cx, cy, optional cam_to_base 4x4) and depth are optional; what
is missing is recorded in dataset.json under "missing" and printed, with the stages it limits.
A binary affordance mask becomes a map by the same rule as synthetic data (docs/DATA.md); a
graded map is kept as given.
"""

from __future__ import annotations

import base64
import csv
import json
import re
from pathlib import Path

import cv2
import numpy as np

from iga_jax import io
from iga_jax.data.dataset import (
    DatasetError,
    affordance_png,
    encode_png,
    mask_axis,
    mask_boxes,
    mask_to_affordance,
    write_dataset_json,
    write_scene,
)
from iga_jax.data.records import read_png
from iga_jax.data.sim.grammar import DIRECTIONS

MISSING_EFFECTS = {
    "depth": "`iga control` gives actions in image pixels (2-D) only; closed-loop simulation needs synthetic scenes",
    "intrinsics": "pixels cannot be deprojected: actions are 2-D; rotation augmentation marks samples 2-D",
    "extrinsics": "actions stay in the camera frame (no camera-to-base transform)",
}


def _safe(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._-")
    return s or "x"


def _camera(src: Path, h: int, w: int) -> dict:
    cam = {"width": w, "height": h}
    f = src / "camera.json"
    if f.is_file():
        c = io.read_json(f, DatasetError)
        for k in ("fx", "fy", "cx", "cy"):
            if k not in c:
                raise DatasetError(f"{f}: {k}: missing (need fx, fy, cx, cy)")
            cam[k] = float(c[k])
        if "cam_to_base" in c:
            m = np.asarray(c["cam_to_base"], float)
            if m.shape != (4, 4):
                raise DatasetError(f"{f}: cam_to_base: expected a 4x4 matrix, found shape {m.shape}")
            cam["cam_to_base"] = m.tolist()
    return cam


def _goal(value, where: str) -> dict | None:
    if value is None or value == "":
        return None
    if isinstance(value, dict):
        if "pixel" in value:
            return {"type": "pixel", "pixel": [float(v) for v in value["pixel"]]}
        value = value.get("direction", "")
    s = str(value).strip()
    if s in DIRECTIONS:
        return {"type": "direction", "name": s, "vector": list(DIRECTIONS[s][0])}
    m = re.fullmatch(r"\s*([-0-9.]+)\s*[, ]\s*([-0-9.]+)\s*", s)
    if m:
        return {"type": "pixel", "pixel": [float(m.group(1)), float(m.group(2))]}
    raise DatasetError(f"{where}: goal: expected one of {list(DIRECTIONS)} or 'u,v' pixels, found {s!r}")


def _axis(region: np.ndarray) -> dict:
    """The grasp region's principal axis in the image (no 3-D axis without a simulator)."""
    c, ang = mask_axis(region)
    return {"image_center": c, "image_angle_deg": ang}


def _write_imported(out: Path, sid: str, split: str, camera: dict, objects: list[dict], tasks: list[dict], files: dict[str, bytes],
                    source: dict, splits: dict[str, list[str]], missing: dict[str, list[str]]) -> int:
    """Write one imported scene (scene.json and its files), note it in `splits` and `missing`; its task count."""
    scene = {"id": sid, "split": split, "rgb": "rgb.png", "depth": "depth.png" if "depth.png" in files else None, "camera": camera,
             "objects": objects, "tasks": tasks, "source": source}
    write_scene(out / "scenes", scene, files)
    splits.setdefault(split, []).append(sid)
    _note_missing(missing, sid, scene)
    return len(tasks)


def _object_entry(o: dict, mask: np.ndarray, files: dict[str, bytes]) -> dict:
    """scene.json's entry for object `o` (id, category, name, parts masks), its mask PNGs added to `files`."""
    files[f"mask_{o['id']}.png"] = encode_png(mask)
    parts = {}
    for p, pm in o["parts"].items():
        files[f"mask_{o['id']}_{p}.png"] = encode_png(pm)
        parts[p] = f"mask_{o['id']}_{p}.png"
    bbox, obb = mask_boxes(mask)
    return {"id": o["id"], "category": o["category"], "name": o["name"], "mask": f"mask_{o['id']}.png", "bbox": bbox, "obb": obb, "parts": parts}


def _task_extras(task: dict, row: dict, region: np.ndarray, where: str) -> dict:
    """`task` with what its label row adds: a grasp's axis, a push's goal (required), the intent."""
    if row["action"] == "grasp":
        task["axis"] = _axis(region)
    goal = _goal(row.get("goal"), where)
    if row["action"] == "push" and goal is None:
        raise DatasetError(f"{where}: goal: a push needs a goal (a direction or 'u,v' pixels)")
    if goal:
        task["goal"] = goal
    if row.get("intent"):
        task["intent"] = str(row["intent"])  # the affordance's own name; `action` is the primitive
    return task


def _affordance_from(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(stored uint16 map, region mask) from a labeled affordance image: binary masks are smoothed
    by the dataset rule, graded maps kept."""
    a = img.astype(np.float64)
    region = a > 0
    if not region.any():
        raise DatasetError("affordance map is empty")
    if len(np.unique(a[region])) <= 2 and a[region].min() >= 0.5 * a.max():  # a painted binary mask
        return affordance_png(mask_to_affordance(region)), region
    return affordance_png(a), region


def _task_split(row: dict, where: str) -> dict:
    out = {}
    for k in ("object", "instruction"):
        v = row.get(f"{k}_split") or (row.get("split") if isinstance(row.get("split"), dict) else None)
        v = v.get(k, "seen") if isinstance(v, dict) else (v or "seen")
        if v not in ("seen", "unseen"):
            raise DatasetError(f"{where}: {k}_split: expected seen or unseen, found {v!r}")
        out[k] = v
    return out


def _finish(out: Path, splits: dict[str, list[str]], missing: dict[str, list[str]], total: int, fmt: str) -> dict:
    report = {k: f"absent in {len(v)} of {total} scenes ({', '.join(v[:5])}{', ...' if len(v) > 5 else ''}): {MISSING_EFFECTS[k]}" for k, v in missing.items() if v}
    write_dataset_json(out, splits, name=out.name, created_by=f"iga data import --format {fmt}", missing=report)
    return {"path": str(out), "scenes": total, "tasks": None, "missing": report}


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise DatasetError(f"{out}: exists; pass --overwrite to replace it")
        import shutil

        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


# ---------------------------------------------------------------- folder


def _rows(src: Path) -> tuple[list[dict], Path]:
    for name in ("labels.csv", "labels.json"):
        f = src / name
        if f.is_file():
            if name.endswith(".csv"):
                with open(f, newline="") as fh:
                    return [dict(r) for r in csv.DictReader(fh)], f
            rows = io.read_json(f, DatasetError)
            if not isinstance(rows, list):
                raise DatasetError(f"{f}: expected a list of rows, found {type(rows).__name__}")
            return rows, f
    raise DatasetError(f"{src}: no labels.csv or labels.json (one row per image and instruction)")


def import_folder(src: str | Path, out: str | Path, *, overwrite: bool = False) -> dict:
    src, out = Path(src), Path(out)
    rows, label_file = _rows(src)
    _prepare_out(out, overwrite)
    by_image: dict[str, list[tuple[int, dict]]] = {}
    for i, r in enumerate(rows):
        for k in ("image", "instruction", "action", "affordance"):
            if not r.get(k):
                raise DatasetError(f"{label_file}: row {i + 1}: {k}: missing")
        by_image.setdefault(r["image"], []).append((i, r))
    splits: dict[str, list[str]] = {}
    missing: dict[str, list[str]] = {"depth": [], "intrinsics": [], "extrinsics": []}
    n_tasks = 0
    for image, items in by_image.items():
        sid = _safe(Path(image).stem)
        bgr = read_png(src / image, channels=3) if (src / image).suffix.lower() == ".png" else _read_any(src / image)
        h, w = bgr.shape[:2]
        files = {"rgb.png": encode_png(bgr)}
        cam = _camera(src, h, w)
        depth_name = next((r.get("depth") for _, r in items if r.get("depth")), None)
        if depth_name:
            d = read_png(src / depth_name, channels=1)
            if d.dtype != np.uint16 or d.shape != (h, w):
                raise DatasetError(f"{src / depth_name}: depth: expected a {w}x{h} 16-bit PNG in mm, found {d.shape[1]}x{d.shape[0]} {d.dtype}")
            files["depth.png"] = encode_png(d)
        objects: dict[str, dict] = {}
        tasks = []
        for k, (i, r) in enumerate(items):
            where = f"{label_file}: row {i + 1}"
            if r["action"] not in ("grasp", "push"):
                raise DatasetError(f"{where}: action: expected grasp or push, found {r['action']!r}")
            aff = read_png(src / r["affordance"], channels=1)
            if aff.shape != (h, w):
                raise DatasetError(f"{src / r['affordance']}: affordance: size {aff.shape[1]}x{aff.shape[0]} does not match the image's {w}x{h}")
            try:
                amap, region = _affordance_from(aff)
            except DatasetError as e:
                raise DatasetError(f"{src / r['affordance']}: {e}") from None
            oname = r.get("object") or r.get("category") or "object"
            o = objects.setdefault(oname, {"id": len(objects) + 1, "category": r.get("category") or re.sub(r"[#_]?\d+$", "", oname) or oname, "name": oname, "union": np.zeros((h, w), bool), "mask": None, "parts": {}})
            if r.get("mask") and o["mask"] is None:
                m = read_png(src / r["mask"], channels=1) > 0
                if m.shape != (h, w):
                    raise DatasetError(f"{src / r['mask']}: mask: size {m.shape[1]}x{m.shape[0]} does not match the image's {w}x{h}")
                o["mask"] = m
            o["union"] |= region
            part = _safe(r.get("part") or f"region_{k:02d}")
            o["parts"].setdefault(part, np.zeros((h, w), bool))
            o["parts"][part] |= region
            tid = f"t{k:02d}"
            files[f"affordance_{tid}.png"] = encode_png(amap)
            task = {"id": tid, "instruction": r["instruction"], "action": r["action"], "target": o["id"], "part": part, "affordance": f"affordance_{tid}.png", "split": _task_split(r, where)}
            tasks.append(_task_extras(task, r, region, where))
        scene_objects = [_object_entry(o, o["mask"] if o["mask"] is not None else o["union"], files) for o in objects.values()]
        split = next((r.get("split") for _, r in items if isinstance(r.get("split"), str) and r.get("split")), "train")
        n_tasks += _write_imported(out, sid, split, cam, scene_objects, tasks, files, {"importer": "folder", "image": image}, splits, missing)
    res = _finish(out, splits, missing, len(by_image), "folder")
    res["tasks"] = n_tasks
    return res


def _read_any(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: file missing or not a readable image")
    return img


def _note_missing(missing: dict, sid: str, scene: dict) -> None:
    if scene["depth"] is None:
        missing["depth"].append(sid)
    if "fx" not in scene["camera"]:
        missing["intrinsics"].append(sid)
    if "cam_to_base" not in scene["camera"]:
        missing["extrinsics"].append(sid)


# ---------------------------------------------------------------- labelme


def _rasterise(shape: dict, h: int, w: int, where: str) -> np.ndarray:
    pts = np.asarray(shape.get("points", []), np.float64)
    m = np.zeros((h, w), np.uint8)
    kind = shape.get("shape_type", "polygon")
    if kind == "polygon" and len(pts) >= 3:
        cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    elif kind == "rectangle" and len(pts) == 2:
        (x0, y0), (x1, y1) = np.round(pts).astype(int)
        cv2.rectangle(m, (min(x0, x1), min(y0, y1)), (max(x0, x1), max(y0, y1)), 1, -1)
    else:
        raise DatasetError(f"{where}: shape_type {kind!r} with {len(pts)} points: expected a polygon (>= 3 points) or a rectangle")
    return m > 0


def _labelme_image(f: Path, doc: dict) -> np.ndarray:
    p = f.parent / doc.get("imagePath", "")
    if doc.get("imagePath") and p.is_file():
        return _read_any(p)
    if doc.get("imageData"):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(doc["imageData"]), np.uint8), cv2.IMREAD_COLOR)
        if img is not None:
            return img
    raise DatasetError(f"{f}: imagePath: {p} missing and no usable imageData")


def _sidecar(src: Path, f: Path, doc: dict) -> list[dict]:
    own = f.with_name(f.stem + ".instructions.json")
    if own.is_file():
        return json.loads(own.read_text())
    g = src / "instructions.json"
    if g.is_file():
        keys = {f.stem, f.name, doc.get("imagePath", ""), Path(doc.get("imagePath", "")).name}
        return [r for r in json.loads(g.read_text()) if r.get("image") in keys]
    return []


def import_labelme(src: str | Path, out: str | Path, *, overwrite: bool = False) -> dict:
    src, out = Path(src), Path(out)
    files_ = sorted(f for f in src.glob("*.json") if f.name not in ("instructions.json", "camera.json") and not f.name.endswith(".instructions.json"))
    if not files_:
        raise DatasetError(f"{src}: no LabelMe .json files")
    _prepare_out(out, overwrite)
    splits: dict[str, list[str]] = {}
    missing: dict[str, list[str]] = {"depth": [], "intrinsics": [], "extrinsics": []}
    n_tasks = 0
    for f in files_:
        doc = io.read_json(f, DatasetError, expect=dict)
        if "shapes" not in doc:
            raise DatasetError(f"{f}: shapes: missing (not a LabelMe file)")
        bgr = _labelme_image(f, doc)
        h, w = bgr.shape[:2]
        if (doc.get("imageHeight"), doc.get("imageWidth")) not in ((None, None), (h, w)):
            raise DatasetError(f"{f}: imageHeight/imageWidth {doc.get('imageHeight')}x{doc.get('imageWidth')} do not match the image's {h}x{w}")
        sid = _safe(f.stem)
        objs: dict[str, dict] = {}
        for j, s in enumerate(doc["shapes"]):
            label = str(s.get("label", "")).strip()
            if not label:
                raise DatasetError(f"{f}: shapes[{j}].label: empty")
            oname, _, part = label.partition("/")
            o = objs.setdefault(oname, {"id": len(objs) + 1, "name": oname, "category": re.sub(r"[#_]?\d+$", "", oname) or oname, "whole": None, "parts": {}})
            m = _rasterise(s, h, w, f"{f}: shapes[{j}] ({label})")
            if part:
                o["parts"].setdefault(_safe(part), np.zeros((h, w), bool))
                o["parts"][_safe(part)] |= m
            else:
                o["whole"] = m if o["whole"] is None else (o["whole"] | m)
        files = {"rgb.png": encode_png(bgr)}
        depth_f = f.with_name(f.stem + "_depth.png")
        if depth_f.is_file():
            d = read_png(depth_f, channels=1)
            if d.dtype != np.uint16 or d.shape != (h, w):
                raise DatasetError(f"{depth_f}: depth: expected a {w}x{h} 16-bit PNG in mm, found {d.shape[1]}x{d.shape[0]} {d.dtype}")
            files["depth.png"] = encode_png(d)
        scene_objects = [_object_entry(o, o["whole"] if o["whole"] is not None else np.any(list(o["parts"].values()), axis=0), files)
                         for o in objs.values()]
        tasks = []
        for k, r in enumerate(_sidecar(src, f, doc)):
            where = f"{f.stem} instructions[{k}]"
            for key in ("instruction", "action", "target"):
                if not r.get(key):
                    raise DatasetError(f"{where}: {key}: missing")
            if r["action"] not in ("grasp", "push"):
                raise DatasetError(f"{where}: action: expected grasp or push, found {r['action']!r}")
            if r["target"] not in objs:
                raise DatasetError(f"{where}: target: unknown object {r['target']!r} (labeled: {sorted(objs)})")
            o = objs[r["target"]]
            part = _safe(r["part"]) if r.get("part") else None
            if part is not None and part not in o["parts"]:
                raise DatasetError(f"{where}: part: object {r['target']!r} has no part {r['part']!r} (labeled: {sorted(o['parts'])})")
            region = o["parts"][part] if part else (o["whole"] if o["whole"] is not None else np.any(list(o["parts"].values()), axis=0))
            if not region.any():
                raise DatasetError(f"{where}: the region of {r['target']}/{part} is empty")
            tid = f"t{k:02d}"
            files[f"affordance_{tid}.png"] = encode_png(affordance_png(mask_to_affordance(region)))
            task = {"id": tid, "instruction": r["instruction"], "action": r["action"], "target": o["id"], "affordance": f"affordance_{tid}.png", "split": _task_split(r, where)}
            if part:
                task["part"] = part
            tasks.append(_task_extras(task, r, region, where))
        split = doc.get("flags", {}).get("split") if isinstance(doc.get("flags", {}).get("split"), str) else "train"
        n_tasks += _write_imported(out, sid, split, _camera(src, h, w), scene_objects, tasks, files, {"importer": "labelme", "file": f.name},
                                   splits, missing)
    res = _finish(out, splits, missing, len(files_), "labelme")
    res["tasks"] = n_tasks
    return res


IMPORTERS = {"folder": import_folder, "labelme": import_labelme}
