"""Feature cache format v1: frozen-encoder outputs, computed once, read by training.

    CACHE/
      manifest.json               format/version, encoder fingerprints, shapes, counts, hashes
      text/embeddings-T.npy       [T, Dt] float32, one row per unique instruction (T: 6 digits)
      text/instructions-T.json    the T instruction strings, row-aligned with the embeddings
      shards/shard-00000/         one directory per shard of up to `shard_size` samples
        vision.npy                [N, h, w, Dv] float16   dense OWL-ViT patch features
        text_index.npy            [N] int32               row of the text table
        target.npy                [N, H, W] float16       ground-truth affordance map (any scale)
        region.npy                [N, H, W] uint8         ground-truth region (the instructed part)
        sample_id.npy, image_id.npy, split.npy  [N] unicode   ids and split tags (train | val | test)
        object_split.npy, instruction_split.npy [N] unicode   seen | unseen | unknown (optional)

`object_split` / `instruction_split` say whether the sample's object model and its phrasing were
seen in training (dataset format v1 tags every task with them; records.jsonl may carry them);
`iga eval --report` reports metrics per (object, instruction) group. They were added to v1
without a version bump: a shard that lacks the two files (written before them) reads as
"unknown" for every sample. The manifest counts the groups per shard and in total (`groups`:
{"<object>-object/<instruction>-instruction": n}), counting such a shard as unknown/unknown.

Shards are plain .npy files, opened with `mmap_mode="r"`, so reading a sample touches only its
own pages (measured against ArrayRecord in docs/BENCHMARKS.md). Every file's size and sha256 are in
the manifest, which carries the sha256 of its own canonical JSON (`manifest_sha256`, checked on
every open); `verify` re-hashes the files. Shards and the manifest are written atomically (temporary
name, then rename), and the manifest is rewritten after every shard, so an interrupted build
leaves a valid cache of the completed shards that a rerun can extend. The manifest is the commit
point, so every file it lists is immutable: the text table, which grows, is written under a new
name per size (a kill between writing it and the manifest leaves the old, listed one intact;
tests/reliability/test_cache_preemption.py kills at every write). Caches whose manifest lists
the older fixed names (embeddings.npy, instructions.json) read the same way.

This module needs only numpy: `iga cache info/verify` run without the training stack.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import io
from iga_jax.errors import CacheError

FORMAT = "iga-feature-cache"
VERSION = 1
SHARD_FIELDS = ("vision", "text_index", "target", "region", "sample_id", "image_id", "split", "object_split", "instruction_split")
SPLITS = ("train", "val", "test")
# Seen/unseen tags per sample (optional shard files: older shards read as "unknown").
TAG_FIELDS = ("object_split", "instruction_split")
TAGS = ("seen", "unseen", "unknown")
UNKNOWN = "unknown"
META_FIELDS = ("sample_id", "image_id", "split", *TAG_FIELDS)


def group_name(object_split: str, instruction_split: str) -> str:
    """The name of an (object, instruction) seen/unseen group, as dataset summaries spell it."""
    return f"{object_split}-object/{instruction_split}-instruction"


def fingerprint(
    name: str,
    *,
    weights_id: str,
    weights_sha256: str,
    input_size: Any,
    preprocessing: dict[str, Any],
    output_shape: Sequence[int],
    output_dtype: str,
) -> dict[str, Any]:
    """What identifies an encoder's features: a cache is only extended or trained on with equal ones."""
    return {
        "name": name,
        "weights_id": weights_id,
        "weights_sha256": weights_sha256,
        "input_size": input_size,
        "preprocessing": preprocessing,
        "output_shape": [int(s) for s in output_shape],
        "output_dtype": str(output_dtype),
    }


@dataclasses.dataclass(frozen=True)
class Shapes:
    vision: tuple[int, int, int]  # (h, w, Dv)
    text_dim: int
    map: tuple[int, int]  # (H, W)


def manifest_digest(manifest: dict[str, Any]) -> str:
    """sha256 of a manifest's canonical JSON without its own `manifest_sha256` field.

    The file hashes protect the shards; this protects the manifest (counts, shapes, fingerprints),
    so a flipped byte anywhere in a cache is detected, not only in its arrays.
    """
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _fingerprint_diff(a: dict, b: dict) -> str:
    keys = sorted(set(a) | set(b))
    diffs = [f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]
    return "; ".join(diffs) if diffs else "identical"


# --- writer ----------------------------------------------------------------------------------


class CacheWriter:
    """Appends samples to a cache directory, shard by shard, resumably.

    Opening an existing cache continues it: its fingerprints and shapes must equal the ones
    given (otherwise a CacheError names the difference), `sample_ids` lists what is already
    in it, and new shards get the next free numbers.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        encoders: dict[str, dict[str, Any]],
        shapes: Shapes,
        shard_size: int = 256,
        meta: dict[str, Any] | None = None,
    ):
        self.root = Path(root)
        self.shapes = shapes
        self.shard_size = int(shard_size)
        self._pending: list[dict[str, Any]] = []
        manifest_path = self.root / "manifest.json"
        if manifest_path.exists():
            cache = FeatureCache(self.root)
            m = cache.manifest
            for role, fp in encoders.items():
                old = m["encoders"].get(role)
                if old != fp:
                    raise CacheError(
                        f"{manifest_path}: refusing to append, the {role} encoder fingerprint differs "
                        f"({_fingerprint_diff(old or {}, fp)})"
                    )
            if cache.shapes != shapes:
                raise CacheError(f"{manifest_path}: refusing to append, shapes {cache.shapes} != {shapes}")
            self.manifest = m
            self._instructions = list(cache.instructions)
            self._embeddings = [e for e in np.asarray(cache.text_table)]
            self.sample_ids = set(cache.sample_ids())
            io.sweep_stale(self.root / "shards")  # shards a killed builder was still writing
            io.sweep_stale(self.root)
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            self.manifest = {
                "format": FORMAT,
                "version": VERSION,
                "encoders": encoders,
                "shapes": {"vision": list(shapes.vision), "text": [shapes.text_dim], "map": list(shapes.map)},
                "dtypes": {"vision": "float16", "text": "float32", "target": "float16", "region": "uint8"},
                "count": 0,
                "splits": {},
                "text": {},
                "shards": [],
                "meta": meta or {},
            }
            self._instructions = []
            self._embeddings = []
            self.sample_ids = set()
        self._text_rows = {s: i for i, s in enumerate(self._instructions)}

    def has_instruction(self, instruction: str) -> bool:
        return instruction in self._text_rows

    def text_row(self, instruction: str, embedding: np.ndarray) -> int:
        """Row of `instruction` in the text table, adding it (once) if new."""
        row = self._text_rows.get(instruction)
        if row is None:
            emb = np.asarray(embedding, np.float32).reshape(-1)
            if emb.shape != (self.shapes.text_dim,):
                raise CacheError(
                    f"text embedding for {instruction!r}: expected shape ({self.shapes.text_dim},), found {emb.shape}"
                )
            row = len(self._instructions)
            self._instructions.append(instruction)
            self._embeddings.append(emb)
            self._text_rows[instruction] = row
        return row

    def add(
        self,
        *,
        vision: np.ndarray,
        instruction: str,
        text_embedding: np.ndarray,
        target: np.ndarray,
        region: np.ndarray,
        sample_id: str,
        image_id: str,
        split: str,
        object_split: str = UNKNOWN,
        instruction_split: str = UNKNOWN,
    ) -> None:
        if sample_id in self.sample_ids:
            raise CacheError(f"sample {sample_id!r} is already in {self.root}")
        v = np.asarray(vision)
        if v.shape != self.shapes.vision:
            raise CacheError(f"sample {sample_id}: vision features: expected shape {self.shapes.vision}, found {v.shape}")
        for name, arr in (("target", target), ("region", region)):
            if np.shape(arr) != self.shapes.map:
                raise CacheError(f"sample {sample_id}: {name}: expected shape {self.shapes.map}, found {np.shape(arr)}")
        if split not in SPLITS:
            raise CacheError(f"sample {sample_id}: split: expected one of {SPLITS}, found {split!r}")
        for name, tag in (("object_split", object_split), ("instruction_split", instruction_split)):
            if tag not in TAGS:
                raise CacheError(f"sample {sample_id}: {name}: expected one of {TAGS}, found {tag!r}")
        if not np.isfinite(np.asarray(target, np.float32)).all():
            raise CacheError(f"sample {sample_id}: target map has non-finite values")
        self._pending.append(
            {
                "vision": v.astype(np.float16),
                "text_index": self.text_row(instruction, text_embedding),
                "target": np.asarray(target, np.float16),
                "region": np.asarray(region, bool).astype(np.uint8),
                "sample_id": str(sample_id),
                "image_id": str(image_id),
                "split": split,
                "object_split": object_split,
                "instruction_split": instruction_split,
            }
        )
        self.sample_ids.add(sample_id)
        if len(self._pending) >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        """Write pending samples as one shard, then commit the manifest (both atomic)."""
        if not self._pending:
            return
        samples, self._pending = self._pending, []
        used = {s["name"] for s in self.manifest["shards"]}
        n = len(self.manifest["shards"])
        while f"shard-{n:05d}" in used:
            n += 1
        name = f"shard-{n:05d}"
        shards_dir = self.root / "shards"
        text_before = self.manifest["text"]
        with io.no_space_as_error(shards_dir / name, "writing cache shard"):
            shards_dir.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=shards_dir))
            try:
                files = {}
                for field in SHARD_FIELDS:
                    arr = np.stack([np.asarray(s[field]) for s in samples]) if field in ("vision", "target", "region") else np.asarray([s[field] for s in samples])
                    if field == "text_index":
                        arr = arr.astype(np.int32)
                    path = tmp / f"{field}.npy"
                    io.atomic_save_npy(path, arr)
                    files[f"{field}.npy"] = {"sha256": io.sha256_file(path), "bytes": path.stat().st_size}
                self._write_text_table()
                io.atomic_replace_dir(tmp, shards_dir / name)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                # The manifest on disk still lists the old text table; keep the in-memory copy equal.
                self.manifest["text"] = text_before
                self._pending = samples + self._pending
                raise
        splits: dict[str, int] = {}
        groups: dict[str, int] = {}
        for s in samples:
            splits[s["split"]] = splits.get(s["split"], 0) + 1
            g = group_name(s["object_split"], s["instruction_split"])
            groups[g] = groups.get(g, 0) + 1
        before = {k: self.manifest.get(k) for k in ("shards", "count", "splits", "groups")}
        entry = {"name": name, "count": len(samples), "splits": splits, "groups": dict(sorted(groups.items())), "files": files}
        self.manifest["shards"] = [*self.manifest["shards"], entry]
        self.manifest["count"] = sum(s["count"] for s in self.manifest["shards"])
        totals: dict[str, int] = {}
        group_totals: dict[str, int] = {}
        for sh in self.manifest["shards"]:
            for k, v in sh["splits"].items():
                totals[k] = totals.get(k, 0) + v
            # A shard written before the tags existed counts as unknown/unknown.
            for k, v in sh.get("groups", {group_name(UNKNOWN, UNKNOWN): sh["count"]}).items():
                group_totals[k] = group_totals.get(k, 0) + v
        self.manifest["splits"] = totals
        self.manifest["groups"] = dict(sorted(group_totals.items()))
        try:
            self._commit_manifest()
        except BaseException:
            # Not committed: the shard directory on disk is unlisted, and the next flush reuses its name.
            self.manifest.update(before, text=text_before)
            if before["groups"] is None:
                del self.manifest["groups"]
            self._pending = samples + self._pending
            raise

    def _commit_manifest(self) -> None:
        self.manifest["manifest_sha256"] = manifest_digest(self.manifest)
        io.atomic_write_json(self.root / "manifest.json", self.manifest)
        # Text tables of other sizes are no longer listed: drop them (only after the commit).
        text_dir = self.root / "text"
        listed = set(self.manifest["text"].get("files", {}))
        for p in text_dir.glob("*") if text_dir.is_dir() else ():
            if p.name not in listed and (p.name.startswith(("embeddings", "instructions")) or p.name.startswith(".")):
                p.unlink(missing_ok=True)

    def _write_text_table(self) -> None:
        text_dir = self.root / "text"
        emb = np.stack(self._embeddings).astype(np.float32) if self._embeddings else np.zeros((0, self.shapes.text_dim), np.float32)
        # The table only grows, so rows referenced by earlier shards stay valid. One name per
        # size: the file the committed manifest lists is never overwritten (see the module doc).
        n = len(self._instructions)
        names = {"embeddings": f"embeddings-{n:06d}.npy", "instructions": f"instructions-{n:06d}.json"}
        io.atomic_save_npy(text_dir / names["embeddings"], emb)
        io.atomic_write_json(text_dir / names["instructions"], self._instructions)
        self.manifest["text"] = {
            "count": n,
            "files": {
                name: {"sha256": io.sha256_file(text_dir / name), "bytes": (text_dir / name).stat().st_size}
                for name in names.values()
            },
        }

    def close(self) -> None:
        self.flush()
        if not self.manifest["shards"]:
            with io.no_space_as_error(self.root, "writing cache"):
                self._write_text_table()
                self._commit_manifest()

    def __enter__(self) -> CacheWriter:
        return self

    def __exit__(self, exc_type, *_):
        # On an exception the pending (unflushed) samples are dropped on purpose: the manifest
        # only ever lists complete shards, and a resumed build recomputes the rest.
        if exc_type is None:
            self.close()


# --- reader ----------------------------------------------------------------------------------


class FeatureCache:
    """A feature cache opened for reading. Opening checks structure and sizes; `verify` hashes."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        path = self.root / "manifest.json"
        if not self.root.is_dir():
            raise CacheError(f"feature cache {self.root}: no such directory")
        if not path.exists():
            raise CacheError(f"{self.root} is not a feature cache: it has no manifest.json")
        try:
            self.manifest = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CacheError(f"{path}: not valid JSON ({e})") from None
        m = self.manifest
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise CacheError(f"{path}: format: expected {FORMAT!r}, found {m.get('format') if isinstance(m, dict) else type(m).__name__!r}")
        if m.get("version") != VERSION:
            raise CacheError(
                f"{path}: version: expected {VERSION}, found {m.get('version')!r} "
                "(rebuild the cache with this version of iga-jax)"
            )
        digest = manifest_digest(m)
        if m.get("manifest_sha256") != digest:
            found = m.get("manifest_sha256")
            raise CacheError(
                f"{path}: manifest_sha256: expected {str(found)[:12]}…, found {digest[:12]}… "
                + ("(the field is missing: " if found is None else "(")
                + "the manifest was altered after it was written; rebuild the cache)"
            )
        for key in ("encoders", "shapes", "shards", "text", "count"):
            if key not in m:
                raise CacheError(f"{path}: missing field {key!r}")
        s = m["shapes"]
        self.shapes = Shapes(vision=tuple(s["vision"]), text_dim=int(s["text"][0]), map=tuple(s["map"]))
        self._check_sizes()
        self._open: dict[tuple[int, str], np.ndarray] = {}
        self._text_table: np.ndarray | None = None
        self._index: np.ndarray | None = None  # [count, 2]: (shard, row)
        self._meta: dict[str, np.ndarray] | None = None

    # Cheap structural checks (presence and byte sizes), done on every open.
    def _check_sizes(self) -> None:
        for rel, info in self._all_files():
            p = self.root / rel
            if not p.exists():
                raise CacheError(f"{self.root}: {self._owner(rel)}: file {p.name} is missing")
            size = p.stat().st_size
            if size != info["bytes"]:
                raise CacheError(
                    f"{self.root}: {self._owner(rel)}: file {p.name} has {size} bytes, expected {info['bytes']} "
                    "(truncated or altered; rebuild this shard)"
                )

    @staticmethod
    def _owner(rel: str) -> str:
        parts = Path(rel).parts
        return f"shard {parts[1]}" if parts[0] == "shards" else "text table"

    def _all_files(self) -> Iterator[tuple[str, dict]]:
        for name, info in self.manifest["text"].get("files", {}).items():
            yield f"text/{name}", info
        for sh in self.manifest["shards"]:
            for name, info in sh["files"].items():
                yield f"shards/{sh['name']}/{name}", info

    def verify(self, progress: bool = False) -> dict[str, Any]:
        """Re-hash every file and check every shard's shapes; raises CacheError naming the shard."""
        files = list(self._all_files())
        it = files
        if progress:
            try:
                from tqdm import tqdm

                it = tqdm(files, desc="verify", unit="file", disable=None)
            except ImportError:
                pass
        nbytes = 0
        for rel, info in it:
            digest = io.sha256_file(self.root / rel)
            if digest != info["sha256"]:
                raise CacheError(
                    f"{self.root}: {self._owner(rel)}: file {Path(rel).name}: sha256 mismatch "
                    f"(expected {info['sha256'][:12]}…, found {digest[:12]}…); the shard is corrupt, rebuild it"
                )
            nbytes += info["bytes"]
        for k, sh in enumerate(self.manifest["shards"]):
            n = sh["count"]
            expect = {
                "vision": ((n, *self.shapes.vision), np.float16),
                "text_index": ((n,), np.int32),
                "target": ((n, *self.shapes.map), np.float16),
                "region": ((n, *self.shapes.map), np.uint8),
            }
            for field, (shape, dtype) in expect.items():
                arr = self._array(k, field)
                if arr.shape != shape or arr.dtype != dtype:
                    raise CacheError(
                        f"{self.root}: shard {sh['name']}: {field}.npy: expected {shape} {np.dtype(dtype)}, "
                        f"found {arr.shape} {arr.dtype}"
                    )
            for field in ("sample_id", "image_id", "split", *TAG_FIELDS):
                if field in TAG_FIELDS and f"{field}.npy" not in sh["files"]:
                    continue  # written before the tags existed: reads as unknown
                arr = self._array(k, field)
                if arr.shape != (n,) or arr.dtype.kind != "U":
                    raise CacheError(
                        f"{self.root}: shard {sh['name']}: {field}.npy: expected ({n},) unicode, found {arr.shape} {arr.dtype}"
                    )
                allowed = SPLITS if field == "split" else TAGS if field in TAG_FIELDS else None
                bad = sorted(set(np.asarray(arr).tolist()) - set(allowed)) if allowed else []
                if bad:
                    raise CacheError(f"{self.root}: shard {sh['name']}: {field}.npy: expected values in {allowed}, found {bad[0]!r}")
            ti = self._array(k, "text_index")
            if n and (ti.min() < 0 or ti.max() >= self.manifest["text"]["count"]):
                raise CacheError(f"{self.root}: shard {sh['name']}: text_index out of range of the text table")
        if self.text_table.shape != (self.manifest["text"]["count"], self.shapes.text_dim):
            raise CacheError(f"{self.root}: text table: expected {(self.manifest['text']['count'], self.shapes.text_dim)}, found {self.text_table.shape}")
        return {"files": len(files), "bytes": nbytes, "samples": self.count, "shards": len(self.manifest["shards"])}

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
    def encoders(self) -> dict[str, Any]:
        return self.manifest["encoders"]

    def _text_path(self, kind: str) -> Path:
        """The text-table file of `kind` ("embeddings" or "instructions") that the manifest lists."""
        legacy = {"embeddings": "embeddings.npy", "instructions": "instructions.json"}[kind]
        listed = [n for n in self.manifest["text"].get("files", {}) if n.startswith(kind)]
        return self.root / "text" / (listed[0] if listed else legacy)

    @property
    def instructions(self) -> list[str]:
        p = self._text_path("instructions")
        return json.loads(p.read_text()) if p.exists() else []

    @property
    def text_table(self) -> np.ndarray:
        if self._text_table is None:
            p = self._text_path("embeddings")
            self._text_table = np.load(p, allow_pickle=False) if p.exists() else np.zeros((0, self.shapes.text_dim), np.float32)
        return self._text_table

    def _array(self, shard: int, field: str) -> np.ndarray:
        key = (shard, field)
        if key not in self._open:
            path = self.root / "shards" / self.manifest["shards"][shard]["name"] / f"{field}.npy"
            try:
                self._open[key] = np.load(path, mmap_mode="r", allow_pickle=False)
            except ValueError as e:
                raise CacheError(f"{path}: unreadable .npy ({e})") from None
        return self._open[key]

    def _build_index(self) -> None:
        rows = [np.stack([np.full(sh["count"], k), np.arange(sh["count"])], 1) for k, sh in enumerate(self.manifest["shards"])]
        self._index = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)
        meta: dict[str, list[np.ndarray]] = {f: [] for f in META_FIELDS}
        for k, sh in enumerate(self.manifest["shards"]):
            for f in meta:
                if f in TAG_FIELDS and f"{f}.npy" not in sh["files"]:
                    meta[f].append(np.full(sh["count"], UNKNOWN))  # a shard from before the tags
                else:
                    meta[f].append(np.asarray(self._array(k, f)))
        self._meta = {f: np.concatenate(v) if v else np.zeros(0, str) for f, v in meta.items()}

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
        if self._index is None:
            self._build_index()
        shard, row = self._index[int(i)]
        ti = int(self._array(shard, "text_index")[row])
        return {
            "vision": np.asarray(self._array(shard, "vision")[row]),
            "text": self.text_table[ti],
            "target": np.asarray(self._array(shard, "target")[row]),
            "region": np.asarray(self._array(shard, "region")[row]),
        }

    def info(self) -> dict[str, Any]:
        m = self.manifest
        total = sum(i["bytes"] for _, i in self._all_files())
        return {
            "path": str(self.root),
            "format": f"{m['format']} v{m['version']}",
            "samples": self.count,
            "splits": m.get("splits", {}),
            "groups": m.get("groups", {group_name(UNKNOWN, UNKNOWN): self.count} if self.count else {}),
            "shards": len(m["shards"]),
            "instructions": m["text"].get("count", 0),
            "shapes": m["shapes"],
            "encoders": m["encoders"],
            "bytes": total,
            "bytes_per_sample": total / max(self.count, 1),
        }


class CacheSource:
    """A random-access source over one split, for `grain.MapDataset.source`.

    The repr is stable (path, split, count): grain requires that to restore iterator state.
    """

    def __init__(self, cache: FeatureCache, split: str):
        self.cache = cache
        self.split = split
        self._idx = cache.indices(split)
        if len(self._idx) == 0:
            raise CacheError(f"{cache.root}: split {split!r} is empty (splits: {cache.manifest.get('splits')})")

    def __len__(self) -> int:
        return len(self._idx)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        return self.cache[self._idx[i]]

    def __repr__(self) -> str:
        return f"CacheSource({str(self.cache.root)!r}, {self.split!r}, n={len(self)})"
