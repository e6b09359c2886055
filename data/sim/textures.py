"""Procedural textures (numpy only): tables and object surfaces get wood, checker, marble, stripes
or speckle patterns. A texture is described by a small JSON dict {kind, seed, colour, ...} and
regenerated from it byte for byte, so a scene spec stays small and reloads exactly.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

TABLE_KINDS = ("wood", "checker", "marble", "plain", "linen")
OBJECT_KINDS = ("stripes", "speckle", "checker")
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


def render(desc: dict) -> np.ndarray:
    """[SIZE, SIZE, 3] uint8 RGB texture of a description."""
    rng = np.random.default_rng(int(desc["seed"]))
    n = SIZE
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
    return (img * 255 + 0.5).astype(np.uint8)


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
