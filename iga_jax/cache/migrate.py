"""`iga cache migrate OLD --out NEW`: a v1 cache (features once per task) rewritten as v2 (once per image).

v1 shards hold the same files as v2 but `vision.npy` is [N, h, w, Dv], one row per sample, and no
`image_row.npy`; shards written before the seen/unseen tags lack `object_split.npy` and
`instruction_split.npy` (read as unknown), and the oldest text table is `text/embeddings.npy` +
`text/instructions.json`. Every v1 file is hashed against its manifest first, so a corrupt cache is
refused rather than converted. The samples are re-added in cache order through CacheWriter,
which keeps one feature row per image (and refuses an image id whose copies differ). NEW is
written under a temporary name and renamed when complete: an interrupted migration leaves
nothing to clean up, and rerunning it starts over (it costs a read and a write of the cache).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax.cache.format import TAG_FIELDS, UNKNOWN, VERSION, Shapes
from iga_jax.cache.reader import check_hashes, check_sizes, load_npy, read_manifest
from iga_jax.cache.writer import write_new_cache
from iga_jax.errors import CacheError


def _v1_text(root: Path, manifest: dict[str, Any]) -> tuple[list[str], np.ndarray]:
    listed = manifest["text"].get("files", {})
    emb = next((n for n in listed if n.startswith("embeddings")), "embeddings.npy")
    ins = next((n for n in listed if n.startswith("instructions")), "instructions.json")
    if not (root / "text" / emb).exists():
        return [], np.zeros((0, manifest["shapes"]["text"][0]), np.float32)
    return json.loads((root / "text" / ins).read_text()), np.load(root / "text" / emb, allow_pickle=False)


def v1_samples(root: Path, manifest: dict[str, Any]) -> Iterator[dict[str, Any]]:
    """The samples of a v1 cache in cache order, as `CacheWriter.add` keyword arguments."""
    texts, table = _v1_text(root, manifest)
    for sh in manifest["shards"]:
        d = root / "shards" / sh["name"]
        a = {f: load_npy(d / f"{f}.npy") for f in ("vision", "text_index", "target", "region", "sample_id", "image_id", "split")}
        for f in TAG_FIELDS:
            a[f] = load_npy(d / f"{f}.npy") if f"{f}.npy" in sh["files"] else np.full(sh["count"], UNKNOWN)
        for row in range(sh["count"]):
            ti = int(a["text_index"][row])
            if not 0 <= ti < len(texts):
                raise CacheError(f"{root}: shard {sh['name']}: text_index out of range of the text table")
            yield {
                "vision": np.asarray(a["vision"][row]),
                "instruction": texts[ti],
                "text_embedding": table[ti],
                "target": np.asarray(a["target"][row]),
                "region": np.asarray(a["region"][row]),
                **{f: str(a[f][row]) for f in ("sample_id", "image_id", "split", *TAG_FIELDS)},
            }


def migrate(src: str | os.PathLike, out: str | os.PathLike, *, shard_size: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Convert the v1 cache at `src` into a new v2 cache at `out`; returns the new cache's info."""
    src, out = Path(src), Path(out)
    m = read_manifest(src)
    if m.get("version") == VERSION:
        raise CacheError(f"{src / 'manifest.json'}: already format v{VERSION}; nothing to migrate")
    if m.get("version") != 1:
        raise CacheError(f"{src / 'manifest.json'}: version: expected 1 (the format migrate converts), found {m.get('version')!r}")
    if out.exists() and any(out.iterdir()):
        raise CacheError(f"{out} exists; migrate writes a new cache (remove it or pick another --out)")
    check_sizes(src, m)
    check_hashes(src, m)  # a corrupt cache must not become a valid-looking new one
    s = m["shapes"]
    shapes = Shapes(vision=tuple(s["vision"]), text_dim=int(s["text"][0]), map=tuple(s["map"]))
    size = shard_size or max([sh["count"] for sh in m["shards"]] or [256])
    meta = {**m.get("meta", {}), "migrated_from": {"path": str(src.absolute()), "version": 1, "manifest_sha256": m["manifest_sha256"]}}
    return write_new_cache(out, v1_samples(src, m), encoders=m["encoders"], shapes=shapes, shard_size=size, meta=meta,
                           total=m["count"], desc="cache migrate", progress=progress)
