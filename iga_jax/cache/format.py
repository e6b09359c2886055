"""Feature cache format v2: what is on disk, and the names and checks every module shares.

    CACHE/
      manifest.json               format/version, encoder fingerprints, shapes, counts, hashes
      text/embeddings-T.npy       [T, Dt] float32, one row per unique instruction (T: 6 digits)
      text/instructions-T.json    the T instruction strings, row-aligned with the embeddings
      shards/shard-00000/         one directory per shard of about `shard_size` samples
        vision.npy                [M, h, w, Dv] float16   dense patch features, one row per *image*
        image_row.npy             [N] int32               row of vision.npy holding the sample's image
        text_index.npy            [N] int32               row of the text table
        target.npy                [N, H, W] float16       ground-truth affordance map (any scale)
        region.npy                [N, H, W] uint8         ground-truth region (the instructed part)
        sample_id.npy, image_id.npy, split.npy  [N] unicode   ids and split tags (train | val | test)
        object_split.npy, instruction_split.npy [N] unicode   seen | unseen | unknown

Why v2: a scene carries several tasks (the demo: 970 tasks on 120 images), and v1 stored the
vision features once per task, so ~8 identical copies of every image's features. v2 stores them
once per image; each sample points at its image's row. A shard closes at the first image boundary
after `shard_size` samples, so an image's tasks share one shard and one row (an image whose tasks
arrive apart, e.g. appended to the dataset later, gets one row per shard it lands in). `verify`
checks that every row is used and that all samples of a row name one image.

A v1 cache is refused on open with the command that converts it (`iga cache migrate`,
iga_jax/cache/migrate.py), which copies maps and ids and keeps one feature row per image.

`object_split` / `instruction_split` say whether the sample's object model and its phrasing were
seen in training; `iga eval --report` reports metrics per (object, instruction) group, and the
manifest counts the groups per shard and in total (`groups`: {"<object>-object/<instruction>-instruction": n}).

Shards are plain .npy files, opened with `mmap_mode="r"`, so reading a sample touches only its
own pages (measured against ArrayRecord in docs/BENCHMARKS.md). Every file's size and sha256 are in
the manifest, which carries the sha256 of its own canonical JSON (`manifest_sha256`, checked on
every open); `verify` re-hashes the files. Shards and the manifest are written atomically (temporary
name, then rename), and the manifest is rewritten after every shard, so an interrupted build
leaves a valid cache of the completed shards that a rerun can extend. The manifest is the commit
point, so every file it lists is immutable: the text table, which grows, is written under a new
name per size (a kill between writing it and the manifest leaves the old, listed one intact;
tests/reliability/test_cache_preemption.py kills at every write).

The package needs only numpy: `iga cache info/verify/migrate` run without the training stack.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from typing import Any

FORMAT = "iga-feature-cache"
VERSION = 2
# Per-sample shard files ([N] rows); vision.npy has one row per image instead.
# `intent` is the task's affordance name (grasp, contain, cut, ...; "" when the dataset names none),
# so offline metrics can be grouped by it (docs/DATA.md).
SAMPLE_FIELDS = ("image_row", "text_index", "target", "region", "sample_id", "image_id", "split", "object_split", "instruction_split", "intent")
SHARD_FIELDS = ("vision", *SAMPLE_FIELDS)
SPLITS = ("train", "val", "test")
# Seen/unseen tags per sample.
TAG_FIELDS = ("object_split", "instruction_split")
TAGS = ("seen", "unseen", "unknown")
UNKNOWN = "unknown"
META_FIELDS = ("sample_id", "image_id", "split", *TAG_FIELDS, "intent")
DTYPES = {"vision": "float16", "text": "float32", "target": "float16", "region": "uint8", "image_row": "int32", "text_index": "int32"}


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


def version_error(path: Any, found: Any) -> str:
    """The refusal of a cache of another format version, with what to do about it."""
    root = getattr(path, "parent", path)
    if found == 1:
        return (f"{path}: version: expected {VERSION}, found 1 (v1 stores vision features once per task; "
                f"convert it with `iga cache migrate {root} --out NEW_DIR`, or rebuild it)")
    return f"{path}: version: expected {VERSION}, found {found!r} (rebuild the cache with this version of iga-jax)"
