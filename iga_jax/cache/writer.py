"""CacheWriter: appends samples to a cache directory, shard by shard, resumably (format: format.py)."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax import io
from iga_jax.cache.format import (
    DTYPES,
    FORMAT,
    SAMPLE_FIELDS,
    SPLITS,
    TAGS,
    UNKNOWN,
    VERSION,
    Shapes,
    group_name,
    manifest_digest,
)
from iga_jax.cache.reader import FeatureCache
from iga_jax.errors import CacheError
from iga_jax.fingerprints import fingerprint_diff
from iga_jax.instructions import instruction_key


class CacheWriter:
    """Appends samples to a cache directory, shard by shard, resumably.

    Opening an existing cache continues it: its fingerprints and shapes must equal the ones
    given (otherwise a CacheError names the difference), `sample_ids` lists what is already
    in it, and new shards get the next free numbers. Samples of one image (equal `image_id`)
    added one after another share one row of vision features.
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
        self._pending_vision: list[np.ndarray] = []  # one row per image of the pending shard
        self._pending_rows: dict[str, int] = {}  # image_id -> row of _pending_vision
        manifest_path = self.root / "manifest.json"
        if manifest_path.exists():
            cache = FeatureCache(self.root)
            m = cache.manifest
            for role, fp in encoders.items():
                old = m["encoders"].get(role)
                if old != fp:
                    raise CacheError(
                        f"{manifest_path}: refusing to append, the {role} encoder fingerprint differs "
                        f"({fingerprint_diff(old or {}, fp)})"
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
                "dtypes": dict(DTYPES),
                "count": 0,
                "images": 0,
                "splits": {},
                "groups": {},
                "text": {},
                "shards": [],
                "meta": meta or {},
            }
            self._instructions = []
            self._embeddings = []
            self.sample_ids = set()
        # Keyed by instruction_key: two spellings of one instruction share one embedding row, as they
        # share one row of the robot's table (iga_jax/instructions.py).
        self._text_rows = {instruction_key(s): i for i, s in enumerate(self._instructions)}

    def has_instruction(self, instruction: str) -> bool:
        return instruction_key(instruction) in self._text_rows

    def text_row(self, instruction: str, embedding: np.ndarray) -> int:
        """Row of `instruction` in the text table, adding it (once) if new."""
        row = self._text_rows.get(instruction_key(instruction))
        if row is None:
            emb = np.asarray(embedding, np.float32).reshape(-1)
            if emb.shape != (self.shapes.text_dim,):
                raise CacheError(
                    f"text embedding for {instruction!r}: expected shape ({self.shapes.text_dim},), found {emb.shape}"
                )
            row = len(self._instructions)
            self._instructions.append(instruction)
            self._embeddings.append(emb)
            self._text_rows[instruction_key(instruction)] = row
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
        intent: str | None = "",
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
        image_id = str(image_id)
        v16 = v.astype(np.float16)
        row = self._pending_rows.get(image_id)
        if row is not None and not np.array_equal(self._pending_vision[row], v16):
            raise CacheError(
                f"sample {sample_id}: image_id {image_id!r}: expected the vision features of the earlier samples "
                "of this image, found different ones (two images share one image_id)"
            )
        # A shard closes at an image boundary, so the tasks of one image share one feature row.
        if row is None and len(self._pending) >= self.shard_size:
            self.flush()
        if row is None:
            row = len(self._pending_vision)
            self._pending_vision.append(v16)
            self._pending_rows[image_id] = row
        self._pending.append(
            {
                "image_row": row,
                "text_index": self.text_row(instruction, text_embedding),
                "target": np.asarray(target, np.float16),
                "region": np.asarray(region, bool).astype(np.uint8),
                "sample_id": str(sample_id),
                "image_id": image_id,
                "split": split,
                "object_split": object_split,
                "instruction_split": instruction_split,
                "intent": str(intent or ""),
            }
        )
        self.sample_ids.add(sample_id)

    def end_image(self) -> None:
        """The last image added has no more samples: close the shard now if it is full.

        A builder that knows its image boundaries calls this, so a failure on the next image
        loses nothing already encoded; without it the shard closes at the next image's first sample.
        """
        if len(self._pending) >= self.shard_size:
            self.flush()

    def _shard_arrays(self, samples: list[dict[str, Any]], vision: list[np.ndarray]) -> dict[str, np.ndarray]:
        arrays = {"vision": np.stack(vision)}
        for field in SAMPLE_FIELDS:
            if field in ("target", "region"):
                arrays[field] = np.stack([s[field] for s in samples])
            else:
                arrays[field] = np.asarray([s[field] for s in samples])
        arrays["image_row"] = arrays["image_row"].astype(np.int32)
        arrays["text_index"] = arrays["text_index"].astype(np.int32)
        return arrays

    def flush(self) -> None:
        """Write pending samples as one shard, then commit the manifest (both atomic)."""
        if not self._pending:
            return
        samples, vision, rows = self._pending, self._pending_vision, self._pending_rows
        self._pending, self._pending_vision, self._pending_rows = [], [], {}

        def restore() -> None:
            # Nothing was committed: keep the samples pending (the next flush retries them).
            self._pending, self._pending_vision, self._pending_rows = samples, vision, rows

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
                for field, arr in self._shard_arrays(samples, vision).items():
                    path = tmp / f"{field}.npy"
                    io.atomic_save_npy(path, arr)
                    files[f"{field}.npy"] = {"sha256": io.sha256_file(path), "bytes": path.stat().st_size}
                self._write_text_table()
                io.atomic_replace_dir(tmp, shards_dir / name)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                # The manifest on disk still lists the old text table; keep the in-memory copy equal.
                self.manifest["text"] = text_before
                restore()
                raise
        splits: dict[str, int] = {}
        groups: dict[str, int] = {}
        for s in samples:
            splits[s["split"]] = splits.get(s["split"], 0) + 1
            g = group_name(s["object_split"], s["instruction_split"])
            groups[g] = groups.get(g, 0) + 1
        before = {k: self.manifest[k] for k in ("shards", "count", "images", "splits", "groups")}
        entry = {"name": name, "count": len(samples), "images": len(vision), "splits": splits,
                 "groups": dict(sorted(groups.items())), "files": files}
        self.manifest["shards"] = [*self.manifest["shards"], entry]
        self._update_totals()
        try:
            self._commit_manifest()
        except BaseException:
            # Not committed: the shard directory on disk is unlisted, and the next flush reuses its name.
            self.manifest.update(before, text=text_before)
            restore()
            raise

    def _update_totals(self) -> None:
        shards = self.manifest["shards"]
        totals: dict[str, int] = {}
        group_totals: dict[str, int] = {}
        for sh in shards:
            for k, v in sh["splits"].items():
                totals[k] = totals.get(k, 0) + v
            for k, v in sh["groups"].items():
                group_totals[k] = group_totals.get(k, 0) + v
        self.manifest["count"] = sum(s["count"] for s in shards)
        self.manifest["images"] = sum(s["images"] for s in shards)
        self.manifest["splits"] = totals
        self.manifest["groups"] = dict(sorted(group_totals.items()))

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
        # size: the file the committed manifest lists is never overwritten (see format.py).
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


def write_new_cache(out: str | os.PathLike, samples: Iterable[dict[str, Any]], *, encoders: dict[str, dict[str, Any]], shapes: Shapes,
                    shard_size: int, meta: dict[str, Any], total: int, desc: str, progress: bool = True) -> dict[str, Any]:
    """A whole new cache at `out` from `CacheWriter.add` keyword dicts (merge and migrate): written into
    a staged directory that replaces `out` (absent or empty: the callers refuse any other) only when
    complete, so a failure leaves nothing half-done.
    Returns the new cache's info."""
    from iga_jax.progress import progress_bar

    out = Path(out)
    with progress_bar(total, desc=desc, unit="sample", enabled=progress) as bar, io.staged_dir(out) as tmp:
        with CacheWriter(tmp, encoders=encoders, shapes=shapes, shard_size=shard_size, meta=meta) as w:
            for sample in samples:
                w.add(**sample)
                bar.update(1)
    return FeatureCache(out).info()
