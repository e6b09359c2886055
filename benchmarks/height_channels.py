"""The height-channel ablation: a copy of a feature cache whose vision rows carry 16 more channels,
the table-relative height map (from each scene's depth image and camera) area-resized to 4x the
feature grid and folded 4x4 into each cell (space-to-depth). Labels and text are hard-linked
unchanged, so a run trained on the copy differs from one trained on the original only by these
channels. The figures: docs/history/2026-12-23-full-recipe.md.

  PYTHONPATH=$PWD python benchmarks/height_channels.py SRC_CACHE OUT_CACHE SCENES_DIR

SCENES_DIR is the `scenes/` folder of the dataset SRC_CACHE was built from. The channels are an
experiment, not a vision spec: no exported bundle computes them, so a run trained on such a cache
is evaluated offline only (`iga eval`, benchmarks/grounding_by_object.py).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from iga_jax import camera, io  # noqa: E402
from iga_jax.cache.format import manifest_digest  # noqa: E402

SCALE_M = 0.02  # 2 cm -> 1.0: the vision features' own std is about 2 per channel


FOLD = 4  # sub-cells per cell side: 16 channels a cell


def heights(depth_m: np.ndarray, K: camera.Intrinsics, T_base_camera: np.ndarray, hw: int) -> np.ndarray:
    """[hw, hw, FOLD*FOLD] table-relative heights / SCALE_M of a depth image, on the squashed square
    grid the vision features use (the image resized to a square without keeping its aspect)."""
    d = np.asarray(depth_m, np.float64)
    z = camera.image_to_base(d, K, T_base_camera)[2]
    valid = d > 0
    if not valid.any():
        raise ValueError("depth image: no valid pixel")
    z = z - np.median(z[valid])  # the table dominates every view: its median is the table's height
    z = np.where(valid, z, 0.0).astype(np.float32)
    f = FOLD
    h = cv2.resize(z, (hw * f, hw * f), interpolation=cv2.INTER_AREA)
    h = np.clip(h / SCALE_M, -2.0, 10.0)
    return h.reshape(hw, f, hw, f).transpose(0, 2, 1, 3).reshape(hw, hw, f * f)


def height_channels(scene_dir: Path, hw: int) -> np.ndarray:
    """heights() of one scene folder of a dataset (its scene.json camera, its depth PNG in mm)."""
    sc = json.loads((scene_dir / "scene.json").read_text())
    cam = sc["camera"]
    d = cv2.imread(str(scene_dir / sc["depth"]), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise SystemExit(f"{scene_dir / sc['depth']}: unreadable depth image")
    return heights(d.astype(np.float64) * 0.001, camera.Intrinsics.from_json(cam), np.asarray(cam["cam_to_base"], np.float64), hw)


def main(src: str, out: str, scenes: str) -> None:
    src, out, scenes = Path(src), Path(out), Path(scenes)
    if not (src / "manifest.json").is_file():
        raise SystemExit(f"{src}: not a feature cache (no manifest.json)")
    if out.exists():
        raise SystemExit(f"{out}: exists; remove it or name another folder")
    m = json.loads((src / "manifest.json").read_text())
    (out / "text").mkdir(parents=True)
    for f in (src / "text").iterdir():
        os.link(f, out / "text" / f.name)
    for sh in m["shards"]:
        sd, od = src / "shards" / sh["name"], out / "shards" / sh["name"]
        od.mkdir(parents=True)
        for f in sd.iterdir():
            if f.name != "vision.npy":
                os.link(f, od / f.name)
        v = np.load(sd / "vision.npy")
        rows, ids = np.load(sd / "image_row.npy"), np.load(sd / "image_id.npy")
        rid = {int(r): str(i) for r, i in zip(rows, ids, strict=True)}
        extra = np.stack([height_channels(scenes / rid[r], v.shape[1]) for r in range(len(v))]).astype(v.dtype)
        nv = np.concatenate([v, extra], axis=-1)
        np.save(od / "vision.npy", nv)
        sh["files"]["vision.npy"] = {"sha256": io.sha256_file(od / "vision.npy"), "bytes": (od / "vision.npy").stat().st_size}
    hwc = m["shapes"]["vision"]
    m["shapes"]["vision"] = [hwc[0], hwc[1], hwc[2] + FOLD * FOLD]
    enc = m["encoders"]["vision"]
    enc["output_shape"] = m["shapes"]["vision"]
    enc["preprocessing"]["height_channels"] = f"table-relative height / {SCALE_M} m, 96x96 area, 4x4 space-to-depth"
    m.pop("manifest_sha256", None)
    m["manifest_sha256"] = manifest_digest(m)
    tmp = out / "manifest.json.tmp"
    tmp.write_text(json.dumps(m))
    os.replace(tmp, out / "manifest.json")  # the manifest last: a cut-short copy is no cache
    print(out, m["shapes"]["vision"], m["count"])


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit("usage: height_channels.py SRC_CACHE OUT_CACHE SCENES_DIR")
    main(*sys.argv[1:4])
