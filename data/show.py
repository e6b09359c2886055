"""`iga data show`: contact sheets, the first thing to look at in a dataset.

One PNG per scene: the RGB with every part mask tinted and named, then one tile per task with
the instruction over its affordance map (a heat overlay) and the instructed part outlined.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import cv2
import numpy as np

from iga_jax import io
from iga_jax.data.dataset import Dataset
from iga_jax.data.records import SceneRecord

TILE_W = 320
PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)]


def _text(img: np.ndarray, lines: list[str], y0: int = 0, scale: float = 0.4, colour=(255, 255, 255)) -> None:
    """Lines of text on a dark band across the top of the tile."""
    band = img[y0 : y0 + 6 + 15 * len(lines)]
    band[:] = (band.astype(np.float32) * 0.35).astype(np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(img, line, (5, y0 + 15 + i * 15), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _fit(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    return cv2.resize(img, (TILE_W, int(round(h * TILE_W / w))), interpolation=cv2.INTER_NEAREST if w < TILE_W else cv2.INTER_AREA)


def parts_tile(sc: SceneRecord) -> np.ndarray:
    """RGB with every part mask tinted in its own colour and labelled 'id category/part'."""
    rgb = sc.load_rgb()
    out = _fit(rgb).astype(np.float32)
    labels = []
    k = 0
    for o in sc.objects:
        masks = [(p, sc.load_mask(o.id, p)) for p in sorted(o.part_paths)] or [("", sc.load_mask(o.id))]
        for pname, m in masks:
            m = _fit(m.astype(np.uint8)) > 0
            col = np.array(PALETTE[k % len(PALETTE)], np.float32)
            out[m] = 0.45 * out[m] + 0.55 * col
            ys, xs = np.nonzero(m)
            if len(xs):
                labels.append((int(xs.mean()), int(ys.mean()), f"{o.id}:{pname or o.category}", tuple(int(c) for c in col)))
            k += 1
    out = out.astype(np.uint8)
    for x, y, s, _ in labels:
        cv2.putText(out, s, (x - 10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (0, 0, 0), 2, cv2.LINE_AA)
        cv2.putText(out, s, (x - 10, y), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1, cv2.LINE_AA)
    _text(out, [f"scene {sc.id} ({sc.split}): {len(sc.objects)} objects, {len(sc.tasks)} tasks"])
    return out


def affordance_overlay(rgb: np.ndarray, amap: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """RGB dimmed, the map as a heat overlay (normalised to its peak), the region outlined."""
    base = rgb.astype(np.float32) * 0.55
    a = amap / max(1e-12, float(amap.max()))
    heat = cv2.applyColorMap((a * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1].astype(np.float32)
    w = np.clip(a * 1.5, 0, 1)[..., None]
    out = (base * (1 - w) + heat * w).astype(np.uint8)
    if region is not None:
        contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, (255, 255, 255), 1)
    return out


def task_tile(sc: SceneRecord, rgb: np.ndarray, t) -> np.ndarray:
    tile = _fit(affordance_overlay(rgb, sc.load_affordance(t), sc.load_region(t)))
    goal = ""
    if t.goal:
        goal = f" goal={t.goal.get('name') or t.goal['type']}" if t.goal["type"] == "direction" else f" goal=object {t.goal.get('object', '?')}"
    tags = f"[{t.id} {t.action} {sc.object(t.target).category}/{t.part or '-'}{goal}; obj {t.object_split}, instr {t.instruction_split}]"
    orig = (t.raw.get("source") or {}).get("original_instruction")
    lines = textwrap.wrap(t.instruction, 44) + ([f"paraphrase of: {orig}"[:60]] if orig else [])
    _text(tile, lines + [tags])
    return tile


def _op_text(src: dict) -> str:
    op = (src.get("ops") or [{}])[0]
    if op.get("op") == "restyle":
        return f"restyle: {src.get('prompt') or ''}"
    if op.get("op", "").startswith("rotate"):
        what = f"object {op['object']}" if "object" in op else "image"
        return f"{op['op']}: {what} by {op['angle_deg']:.1f} deg" + (" (2-D only)" if src.get("two_d_only") else "")
    return str(op.get("op", "?"))


def before_tile(ds: Dataset, sc: SceneRecord) -> np.ndarray | None:
    """The source scene's RGB of a generated scene (the 'before' of a before/after pair), if it is in the dataset."""
    src = sc.raw.get("source") or {}
    if src.get("generator") != "iga data augment" or not src.get("from") or src["from"] not in ds.scene_ids():
        return None
    tile = _fit(ds.scene(src["from"]).load_rgb())
    _text(tile, [f"before: {src['from']}", "after (next tile): " + _op_text(src)[:48]])
    return tile


def contact_sheet(sc: SceneRecord, cols: int = 4, ds: Dataset | None = None) -> np.ndarray:
    rgb = sc.load_rgb()
    before = before_tile(ds, sc) if ds is not None else None
    tiles = ([before] if before is not None else []) + [parts_tile(sc)] + [task_tile(sc, rgb, t) for t in sc.tasks]
    h = tiles[0].shape[0]
    tiles = [t if t.shape[0] == h else cv2.resize(t, (TILE_W, h)) for t in tiles]
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + cols], 1) for i in range(0, len(tiles), cols)]
    return np.concatenate(rows, 0)


def show(dataset: str | Path, out: str | Path, *, max_scenes: int = 16, split: str | None = None, generated: bool = False, progress: bool = False) -> list[Path]:
    """Write one contact sheet per scene (the first `max_scenes`) to `out`; returns the paths.
    A generated scene's sheet starts with its source's RGB (before) next to it (after);
    generated=True: only generated scenes."""
    from iga_jax.data.dataset import encode_png
    from iga_jax.progress import progress_bar

    ds = Dataset(dataset)
    ids = ds.scene_ids(split)
    if generated:
        ids = [s for s in ids if ds.scene(s).raw.get("source", {}).get("generator") == "iga data augment"]
    ids = ids[:max_scenes]
    written = []
    for sid in progress_bar(len(ids), iterable=ids, desc="sheets", unit="scene", enabled=progress):
        sheet = contact_sheet(ds.scene(sid), ds=ds)
        path = Path(out) / f"{sid}.png"
        io.atomic_write_bytes(path, encode_png(sheet, rgb=True))
        written.append(path)
    return written
