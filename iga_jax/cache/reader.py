"""FeatureCache: a cache opened for reading (format: format.py). Opening checks structure and sizes; `verify` hashes."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import io
from iga_jax.cache.format import (
    FORMAT,
    META_FIELDS,
    SPLITS,
    TAG_FIELDS,
    TAGS,
    VERSION,
    Shapes,
    manifest_digest,
    version_error,
)
from iga_jax.errors import CacheError


def read_manifest(root: Path) -> dict[str, Any]:
    """The manifest of the cache at `root`, its format and digest checked (any version)."""
    path = root / "manifest.json"
    if not root.is_dir():
        raise CacheError(f"feature cache {root}: no such directory")
    if not path.exists():
        raise CacheError(f"{root} is not a feature cache: it has no manifest.json")
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CacheError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise CacheError(f"{path}: format: expected {FORMAT!r}, found {m.get('format') if isinstance(m, dict) else type(m).__name__!r}")
    digest = manifest_digest(m)
    if m.get("manifest_sha256") != digest:
        found = m.get("manifest_sha256")
        raise CacheError(
            f"{path}: manifest_sha256: expected {str(found)[:12]}…, found {digest[:12]}… "
            + ("(the field is missing: " if found is None else "(")
            + "the manifest was altered after it was written; rebuild the cache)"
        )
    return m


def listed_files(root: Path, manifest: dict[str, Any]) -> Iterator[tuple[str, dict]]:
    """(path relative to `root`, {"sha256", "bytes"}) of every file a manifest lists."""
    for name, info in manifest["text"].get("files", {}).items():
        yield f"text/{name}", info
    for sh in manifest["shards"]:
        for name, info in sh["files"].items():
            yield f"shards/{sh['name']}/{name}", info


def _owner(rel: str) -> str:
    parts = Path(rel).parts
    return f"shard {parts[1]}" if parts[0] == "shards" else "text table"


def check_sizes(root: Path, manifest: dict[str, Any]) -> None:
    """Cheap structural checks (presence and byte sizes) of every listed file, done on every open."""
    for rel, info in listed_files(root, manifest):
        p = root / rel
        if not p.exists():
            raise CacheError(f"{root}: {_owner(rel)}: file {p.name} is missing")
        size = p.stat().st_size
        if size != info["bytes"]:
            raise CacheError(
                f"{root}: {_owner(rel)}: file {p.name} has {size} bytes, expected {info['bytes']} "
                "(truncated or altered; rebuild this shard)"
            )


def check_hashes(root: Path, manifest: dict[str, Any], progress: bool = False) -> tuple[int, int]:
    """Re-hash every listed file; returns (files, bytes). Raises CacheError naming the shard."""
    files = list(listed_files(root, manifest))
    it = files
    if progress:
        try:
            from tqdm import tqdm

            it = tqdm(files, desc="verify", unit="file", disable=None)
        except ImportError:
            pass
    nbytes = 0
    for rel, info in it:
        digest = io.sha256_file(root / rel)
        if digest != info["sha256"]:
            raise CacheError(
                f"{root}: {_owner(rel)}: file {Path(rel).name}: sha256 mismatch "
                f"(expected {info['sha256'][:12]}…, found {digest[:12]}…); the shard is corrupt, rebuild it"
            )
        nbytes += info["bytes"]
    return len(files), nbytes


def load_npy(path: Path) -> np.ndarray:
    """A shard file, memory-mapped (reading a row touches only its pages)."""
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise CacheError(f"{path}: missing (the shard lacks a field this version of the format has); rebuild the cache") from None
    except ValueError as e:
        raise CacheError(f"{path}: unreadable .npy ({e})") from None


class FeatureCache:
    """A feature cache opened for reading. Opening checks structure and sizes; `verify` hashes."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        m = self.manifest = read_manifest(self.root)
        path = self.root / "manifest.json"
        if m.get("version") != VERSION:
            raise CacheError(version_error(path, m.get("version")))
        for key in ("encoders", "shapes", "shards", "text", "count"):
            if key not in m:
                raise CacheError(f"{path}: missing field {key!r}")
        s = m["shapes"]
        self.shapes = Shapes(vision=tuple(s["vision"]), text_dim=int(s["text"][0]), map=tuple(s["map"]))
        check_sizes(self.root, m)
        self._open: dict[tuple[int, str], np.ndarray] = {}
        self._text_table: np.ndarray | None = None
        self._index: np.ndarray | None = None  # [count, 2]: (shard, row)
        self._meta: dict[str, np.ndarray] | None = None

    def verify(self, progress: bool = False) -> dict[str, Any]:
        """Re-hash every file and check every shard's shapes and image rows; raises CacheError naming the shard."""
        nfiles, nbytes = check_hashes(self.root, self.manifest, progress)
        for k, sh in enumerate(self.manifest["shards"]):
            n, m = sh["count"], sh["images"]
            expect = {
                "vision": ((m, *self.shapes.vision), np.float16),
                "image_row": ((n,), np.int32),
                "text_index": ((n,), np.int32),
                "target": ((n, *self.shapes.map), np.float16),
                "region": ((n, *self.shapes.map), np.uint8),
            }
            where = f"{self.root}: shard {sh['name']}"
            for field, (shape, dtype) in expect.items():
                arr = self._array(k, field)
                if arr.shape != shape or arr.dtype != dtype:
                    raise CacheError(f"{where}: {field}.npy: expected {shape} {np.dtype(dtype)}, found {arr.shape} {arr.dtype}")
            for field in META_FIELDS:
                arr = self._array(k, field)
                if arr.shape != (n,) or arr.dtype.kind != "U":
                    raise CacheError(f"{where}: {field}.npy: expected ({n},) unicode, found {arr.shape} {arr.dtype}")
                allowed = SPLITS if field == "split" else TAGS if field in TAG_FIELDS else None
                bad = sorted(set(np.asarray(arr).tolist()) - set(allowed)) if allowed else []
                if bad:
                    raise CacheError(f"{where}: {field}.npy: expected values in {allowed}, found {bad[0]!r}")
            ti = self._array(k, "text_index")
            if n and (ti.min() < 0 or ti.max() >= self.manifest["text"]["count"]):
                raise CacheError(f"{where}: text_index out of range of the text table")
            self._check_image_rows(k, where)
        if self.text_table.shape != (self.manifest["text"]["count"], self.shapes.text_dim):
            raise CacheError(f"{self.root}: text table: expected {(self.manifest['text']['count'], self.shapes.text_dim)}, found {self.text_table.shape}")
        return {"files": nfiles, "bytes": nbytes, "samples": self.count, "shards": len(self.manifest["shards"])}

    def _check_image_rows(self, k: int, where: str) -> None:
        """Every feature row is some image's, used by its samples only: rows in range, all used, one image id each."""
        rows = np.asarray(self._array(k, "image_row"))
        m = self.manifest["shards"][k]["images"]
        if len(rows) and (rows.min() < 0 or rows.max() >= m):
            raise CacheError(f"{where}: image_row.npy: expected rows in [0, {m}), found {int(rows.min())}..{int(rows.max())}")
        unused = np.setdiff1d(np.arange(m), rows)
        if len(unused):
            raise CacheError(f"{where}: image_row.npy: feature row {int(unused[0])} of vision.npy is used by no sample")
        ids = np.asarray(self._array(k, "image_id"))
        pairs = set(zip(rows.tolist(), ids.tolist(), strict=True))
        if len(pairs) != m:
            row = next(r for r in range(m) if len({i for rr, i in pairs if rr == r}) > 1)
            names = sorted({i for rr, i in pairs if rr == row})
            raise CacheError(f"{where}: image_row.npy: expected one image per feature row, row {row} is shared by images {names[:2]}")

    def check_model(self, feat_hw: int, feat_dim: int, text_dim: int, map_hw: int, where: str = "config") -> None:
        """Refuse features of the wrong shape for a model config, naming both."""
        want = ((feat_hw, feat_hw, feat_dim), text_dim, (map_hw, map_hw))
        have = (self.shapes.vision, self.shapes.text_dim, self.shapes.map)
        names = ("vision features (h, w, Dv)", "text embedding size", "affordance map (H, W)")
        for name, w, h in zip(names, want, have, strict=True):
            if tuple(np.atleast_1d(w)) != tuple(np.atleast_1d(h)):
                raise CacheError(f"{self.root}: {name}: the {where} expects {w}, the cache holds {h}")

    # --- data access --------------------------------------------------------------------------

    @property
    def count(self) -> int:
        return int(self.manifest["count"])

    @property
    def images(self) -> int:
        """Rows of vision features in the cache (one per image and shard)."""
        return int(self.manifest.get("images", 0))

    @property
    def encoders(self) -> dict[str, Any]:
        return self.manifest["encoders"]

    def _text_path(self, kind: str) -> Path | None:
        """The text-table file of `kind` ("embeddings" or "instructions") that the manifest lists."""
        listed = [n for n in self.manifest["text"].get("files", {}) if n.startswith(kind)]
        return self.root / "text" / listed[0] if listed else None

    @property
    def instructions(self) -> list[str]:
        p = self._text_path("instructions")
        return json.loads(p.read_text()) if p is not None else []

    @property
    def text_table(self) -> np.ndarray:
        if self._text_table is None:
            p = self._text_path("embeddings")
            self._text_table = np.load(p, allow_pickle=False) if p is not None else np.zeros((0, self.shapes.text_dim), np.float32)
        return self._text_table

    def _array(self, shard: int, field: str) -> np.ndarray:
        key = (shard, field)
        if key not in self._open:
            self._open[key] = load_npy(self.root / "shards" / self.manifest["shards"][shard]["name"] / f"{field}.npy")
        return self._open[key]

    def _build_index(self) -> None:
        rows = [np.stack([np.full(sh["count"], k), np.arange(sh["count"])], 1) for k, sh in enumerate(self.manifest["shards"])]
        self._index = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)
        meta: dict[str, list[np.ndarray]] = {f: [] for f in META_FIELDS}
        for k in range(len(self.manifest["shards"])):
            for f in meta:
                meta[f].append(np.asarray(self._array(k, f)))
        self._meta = {f: np.concatenate(v) if v else np.zeros(0, str) for f, v in meta.items()}

    def locate(self, i: int) -> tuple[int, int]:
        """(shard, row within the shard) of global sample `i`."""
        if self._index is None:
            self._build_index()
        shard, row = self._index[int(i)]
        return int(shard), int(row)

    def meta(self, field: str) -> np.ndarray:
        """Per-sample [count] unicode array of one of META_FIELDS, in cache order."""
        if field not in META_FIELDS:
            raise KeyError(f"unknown per-sample field {field!r} (expected one of {META_FIELDS})")
        if self._meta is None:
            self._build_index()
        return self._meta[field]

    def sample_ids(self) -> list[str]:
        return [str(s) for s in self.meta("sample_id")]

    def indices(self, split: str) -> np.ndarray:
        """Global indices of the samples of `split`, in cache order."""
        return np.nonzero(self.meta("split") == split)[0]

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        shard, row = self.locate(i)
        ti = int(self._array(shard, "text_index")[row])
        return {
            "vision": np.asarray(self._array(shard, "vision")[int(self._array(shard, "image_row")[row])]),
            "text": self.text_table[ti],
            "target": np.asarray(self._array(shard, "target")[row]),
            "region": np.asarray(self._array(shard, "region")[row]),
        }

    def take(self, indices: Sequence[int] | np.ndarray) -> dict[str, np.ndarray]:
        """The samples at global `indices`, stacked in that order: one fancy-indexed read per shard and field.

        vision/target float16, region uint8, text float32, as stored; only the rows asked for are read.
        """
        if self._index is None:
            self._build_index()
        idx = np.asarray(indices, np.int64)
        loc = self._index[idx]
        n = len(idx)
        out = {
            "vision": np.empty((n, *self.shapes.vision), np.float16),
            "text": np.empty((n, self.shapes.text_dim), np.float32),
            "target": np.empty((n, *self.shapes.map), np.float16),
            "region": np.empty((n, *self.shapes.map), np.uint8),
        }
        for shard in map(int, np.unique(loc[:, 0])):
            at = np.nonzero(loc[:, 0] == shard)[0]
            rows = loc[at, 1]
            image_rows = np.asarray(self._array(shard, "image_row")[rows])
            out["vision"][at] = self._array(shard, "vision")[image_rows]
            out["text"][at] = self.text_table[np.asarray(self._array(shard, "text_index")[rows])]
            out["target"][at] = self._array(shard, "target")[rows]
            out["region"][at] = self._array(shard, "region")[rows]
        return out

    def iter_samples(self) -> Iterator[dict[str, Any]]:
        """Every sample in cache order as `CacheWriter.add` keyword arguments (merge and migrate copy with it)."""
        texts, table = self.instructions, self.text_table
        for k, sh in enumerate(self.manifest["shards"]):
            a = {f: self._array(k, f) for f in ("vision", "image_row", "text_index", "target", "region", *META_FIELDS)}
            for row in range(sh["count"]):
                ti = int(a["text_index"][row])
                yield {
                    "vision": np.asarray(a["vision"][int(a["image_row"][row])]),
                    "instruction": texts[ti],
                    "text_embedding": table[ti],
                    "target": np.asarray(a["target"][row]),
                    "region": np.asarray(a["region"][row]),
                    **{f: str(a[f][row]) for f in META_FIELDS},
                }

    def info(self) -> dict[str, Any]:
        m = self.manifest
        total = sum(i["bytes"] for _, i in listed_files(self.root, m))
        return {
            "path": str(self.root),
            "format": f"{m['format']} v{m['version']}",
            "samples": self.count,
            "images": self.images,
            "splits": m.get("splits", {}),
            "groups": m.get("groups", {}),
            "shards": len(m["shards"]),
            "instructions": m["text"].get("count", 0),
            "shapes": m["shapes"],
            "encoders": m["encoders"],
            "bytes": total,
            "bytes_per_sample": total / max(self.count, 1),
        }
