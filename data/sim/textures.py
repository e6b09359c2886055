"""Procedural textures (numpy only): tables and object surfaces get wood, checker, marble, stripes
or speckle patterns. A texture is described by a small JSON dict {kind, seed, colour, ...} and
regenerated from it byte for byte, so a scene spec stays small and reloads exactly.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

TABLE_KINDS = ("wood", "checker", "marble", "plain", "linen")
OBJECT_KINDS = ("stripes", "speckle", "checker")
# What the camera sees past the table (--appearance strong): a wall and floor in two colours, or
# a blurred room (large soft blobs), or one of the table textures stretched.
BACKGROUND_KINDS = ("gradient", "blobs", "wood", "checker", "marble", "linen")
SIZE = 128


def _noise(rng: np.random.Generator, n: int, octaves: int = 4) -> np.ndarray:
    """Smooth value noise in [0, 1], [n, n]."""
    out = np.zeros((n, n), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        k = 4 * 2**o
        grid = rng.random((k, k)).astype(np.float32)
        out += amp * cv2.resize(grid, (n, n), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    out /= total
    return np.clip((out - out.min()) / max(1e-6, float(out.max() - out.min())), 0, 1)


def render(desc: dict, n: int = SIZE) -> np.ndarray:
    """[n, n, 3] uint8 RGB texture of a description (n = SIZE for the files pybullet loads)."""
    rng = np.random.default_rng(int(desc["seed"]))
    base = np.asarray(desc["colour"], np.float32)[:3]
    kind = desc["kind"]
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) / n
    if kind == "wood":
        warp = _noise(rng, n, 3)
        rings = 0.5 + 0.5 * np.sin((yy * float(desc.get("freq", 18.0)) + 3.0 * warp) * 2 * np.pi)
        shade = 0.75 + 0.25 * rings + 0.1 * (_noise(rng, n, 5) - 0.5)
    elif kind == "checker":
        k = int(desc.get("cells", 8))
        shade = np.where(((xx * k).astype(int) + (yy * k).astype(int)) % 2 == 0, 1.0, 0.72).astype(np.float32)
    elif kind == "marble":
        nz = _noise(rng, n, 5)
        veins = np.abs(np.sin((xx + yy + 2.5 * nz) * 6 * np.pi))
        shade = 0.8 + 0.2 * veins
    elif kind == "linen":
        shade = 0.88 + 0.06 * np.sin(xx * 96 * np.pi) * np.sin(yy * 96 * np.pi) + 0.12 * (_noise(rng, n, 6) - 0.5)
    elif kind == "stripes":
        k = float(desc.get("freq", 6.0))
        shade = np.where(np.sin(yy * k * 2 * np.pi) > 0, 1.0, 0.6).astype(np.float32)
    elif kind == "speckle":
        shade = 0.85 + 0.3 * (rng.random((n, n)).astype(np.float32) > 0.93) - 0.15 * (_noise(rng, n, 6) - 0.5)
    else:  # plain: a faint grain so the table is not a flat colour
        shade = 0.95 + 0.1 * (_noise(rng, n, 6) - 0.5)
    img = np.clip(base[None, None, :] * shade[..., None], 0, 1)
    out = (img * 255 + 0.5).astype(np.uint8)
    for patch in desc.get("patches", ()):
        _paint_patch(out, patch)
    return out


def _paint_patch(img: np.ndarray, patch: dict) -> None:
    """A placemat, sheet or cloth on the table (--appearance strong): a rotated rectangle or an
    ellipse of another texture, in place. Only the table's picture changes, never its shape."""
    n = img.shape[0]
    fill = render({k: v for k, v in patch.items() if k not in ("shape", "center", "size", "angle")}, n)
    mask = np.zeros((n, n), np.uint8)
    c = (float(patch["center"][0]) * n, float(patch["center"][1]) * n)
    size = (float(patch["size"][0]) * n, float(patch["size"][1]) * n)
    if patch["shape"] == "ellipse":
        cv2.ellipse(mask, (round(c[0]), round(c[1])), (round(size[0] / 2), round(size[1] / 2)), float(patch["angle"]), 0, 360, 255, -1)
    else:
        pts = cv2.boxPoints((c, size, float(patch["angle"])))
        cv2.fillPoly(mask, [np.round(pts).astype(np.int32)], 255)
    img[mask > 0] = fill[mask > 0]


def texture_file(desc: dict, cache_dir: str | os.PathLike | None = None) -> Path:
    """The PNG of a texture description, written once per description into a cache folder."""
    key = hashlib.sha1(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:16]
    d = Path(cache_dir or Path(tempfile.gettempdir()) / f"iga-textures-{os.getuid()}")
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{key}.png"
    if not path.exists():
        tmp = d / f".{key}.{os.getpid()}.png"
        cv2.imwrite(str(tmp), cv2.cvtColor(render(desc), cv2.COLOR_RGB2BGR))
        os.replace(tmp, path)
    return path


def background(desc: dict, width: int, height: int) -> np.ndarray:
    """[height, width, 3] uint8 RGB backdrop of a description {kind, seed, colour, colour2}."""
    rng = np.random.default_rng(int(desc["seed"]))
    a = np.asarray(desc["colour"], np.float32)[:3]
    b = np.asarray(desc.get("colour2", desc["colour"]), np.float32)[:3]
    kind = desc["kind"]
    if kind == "gradient":
        t = np.linspace(0.0, 1.0, SIZE, dtype=np.float32)[:, None, None] ** float(rng.uniform(0.5, 2.0))
        img = np.broadcast_to(a * (1 - t) + b * t, (SIZE, SIZE, 3)) * (0.93 + 0.07 * _noise(rng, SIZE, 5))[..., None]
    elif kind == "blobs":
        t = _noise(rng, SIZE, 2)[..., None]
        img = a * (1 - t) + b * t
    else:
        img = render({"kind": kind, "seed": int(desc["seed"]), "colour": [float(c) for c in a]}).astype(np.float32) / 255.0
    img = np.clip(np.asarray(img, np.float32), 0, 1)
    return (cv2.resize(img, (int(width), int(height)), interpolation=cv2.INTER_LINEAR) * 255 + 0.5).astype(np.uint8)


SURFACE_SIZE = 256  # texels over the table top: about 6 mm each on the 1.6 x 1.4 m table, bilinear between them


@functools.lru_cache(maxsize=8)
def _surface(key: str) -> np.ndarray:
    return render(json.loads(key), SURFACE_SIZE).astype(np.float32) / 255.0


def surface(desc: dict) -> np.ndarray:
    """[SURFACE_SIZE, SURFACE_SIZE, 3] float32 in [0, 1]: the table top's picture, row = y, column = x
    of the table's extent (cached: a closed-loop task renders its scene twice)."""
    return _surface(json.dumps(desc, sort_keys=True))
