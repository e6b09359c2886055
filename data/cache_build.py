"""The feature-cache builder: run the frozen encoders once over a dataset, resumably, in shards.

    iga cache build --data DATASET --vision SPEC --text SPEC --out CACHE [--batch N] [--shard i/n]
    iga cache merge --out CACHE PART [PART ...]

Input (until dataset format v1 lands, `read_records` is the one function to replace): DATASET
is a directory holding `records.jsonl`, or the path of such a file. One JSON object per line:

    {"image": "images/0001.png",          # 8-bit RGB (PNG/JPEG/..., or a uint8 [H, W, 3] .npy)
     "instruction": "pick up the mug by its handle",
     "affordance": "maps/0001_a.npy",       # [H, W] map, any scale (.npy float, or 8/16-bit grey PNG)
     "region": "maps/0001_r.png",           # optional mask of the instructed part; default: affordance >= half its max
     "split": "train",                      # optional: train | val | test (default train)
     "object_split": "seen",                # optional: seen | unseen | unknown (default unknown):
     "instruction_split": "unseen",         #   were the object and the phrasing seen in training?
     "intent": "contain",                   # optional: the affordance name, for grouping offline metrics
     "image_id": "0001", "sample_id": "0001-a"}   # optional; default image path and image_id#k

Paths are relative to the JSONL file. Maps are resized to the config's map size (model.map_hw);
like the image, which OWL-ViT squashes to a square, they are squashed, so pixels stay aligned.

Resumability: samples go through `CacheWriter`, which commits whole shards atomically and lists
what is in the cache. A rerun (after a crash or SIGKILL) opens the same cache, skips every sample
already committed and recomputes the rest, so no sample is lost or duplicated. `--shard i/n`
keeps the images whose sha256(image_id) % n == i: n jobs build disjoint parts, `merge` joins them.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import signal
import sys
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from iga_jax.cache import SPLITS, TAGS, UNKNOWN, CacheWriter, FeatureCache, Shapes
from iga_jax.cache.writer import write_new_cache
from iga_jax.errors import CacheError, InputError
from iga_jax.fingerprints import fingerprint_diff
from iga_jax.preprocess import check_rgb

RECORDS_FILE = "records.jsonl"
# OpenCV prints its own decoder warnings for corrupt files; our InputError names the file instead.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
# Fault injection for tests/test_cache_build.py: SIGKILL this process after adding this many samples
# (mid-shard on purpose, so pending samples die with it). Real pre-emption, not a clean exit.
_KILL_AFTER_SAMPLES = "IGA_FAULT_KILL_AFTER_SAMPLES"


@dataclasses.dataclass(frozen=True)
class SampleRecord:
    """One (image, instruction, affordance map) sample, with resolved paths."""

    image: Path
    instruction: str
    affordance: Path
    region: Path | None
    split: str
    image_id: str
    sample_id: str
    where: str  # "FILE:LINE", for error messages
    object_split: str = UNKNOWN  # seen | unseen | unknown: the object model was in training
    instruction_split: str = UNKNOWN  # seen | unseen | unknown: the phrasing was in training
    intent: str = ""  # the affordance name (grasp, contain, cut, ...); "" when the dataset names none


# --- input -----------------------------------------------------------------------------------


def read_dataset_v1(data: Path) -> Iterator[SampleRecord]:
    """The tasks of a dataset in format v1 (docs/DATA.md) as sample records, one per task.

    The region is the instructed part's mask (the map's support when the task names no part);
    the image id is the scene id, so the tasks of one scene share their vision features.
    """
    from iga_jax.data.dataset import Dataset

    ds = Dataset(data)
    for sc in ds.scenes():
        for t in sc.tasks:
            obj = sc.object(t.target)
            region = obj.part_paths.get(t.part) if t.part else None
            yield SampleRecord(
                image=sc.rgb_path,
                instruction=t.instruction.strip(),
                affordance=t.affordance_path,
                region=Path(region) if region else None,
                split=sc.split,
                image_id=sc.id,
                sample_id=f"{sc.id}/{t.id}",
                where=f"{sc.dir / 'scene.json'}: task {t.id}",
                object_split=t.object_split,
                instruction_split=t.instruction_split,
                intent=t.intent or "",
            )


def read_records(data: str | os.PathLike) -> Iterator[SampleRecord]:
    """The samples of a dataset: format v1 (a dir with dataset.json), or a dir with records.jsonl
    (or the .jsonl itself), validated line by line."""
    data = Path(data)
    if (data / "dataset.json").exists():
        yield from read_dataset_v1(data)
        return
    path = data / RECORDS_FILE if data.is_dir() else data
    if not path.exists():
        raise InputError(f"dataset {data}: no {RECORDS_FILE} (expected a directory holding it, or a .jsonl file)")
    root = path.parent
    per_image: dict[str, int] = {}
    seen: set[str] = set()
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{n}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise InputError(f"{where}: not valid JSON ({e.msg})") from None
            if not isinstance(rec, dict):
                raise InputError(f"{where}: expected a JSON object, found {type(rec).__name__}")
            for key in ("image", "instruction", "affordance"):
                if not isinstance(rec.get(key), str) or not rec[key].strip():
                    raise InputError(f"{where}: field {key!r}: expected a non-empty string, found {rec.get(key)!r}")
            split = rec.get("split", "train")
            if split not in SPLITS:
                raise InputError(f"{where}: field 'split': expected one of {SPLITS}, found {split!r}")
            tags = {k: rec.get(k, UNKNOWN) for k in ("object_split", "instruction_split")}
            for k, v in tags.items():
                if v not in TAGS:
                    raise InputError(f"{where}: field {k!r}: expected one of {TAGS}, found {v!r}")
            intent = rec.get("intent", "")
            if not isinstance(intent, str):
                raise InputError(f"{where}: field 'intent': expected a string (grasp, contain, cut, ...), found {intent!r}")
            image_id = str(rec.get("image_id") or rec["image"])
            k = per_image.get(image_id, 0)
            per_image[image_id] = k + 1
            sample_id = str(rec.get("sample_id") or f"{image_id}#{k}")
            if sample_id in seen:
                raise InputError(f"{where}: duplicate sample_id {sample_id!r}")
            seen.add(sample_id)
            yield SampleRecord(
                image=root / rec["image"],
                instruction=rec["instruction"].strip(),
                affordance=root / rec["affordance"],
                region=root / rec["region"] if rec.get("region") else None,
                split=split,
                image_id=image_id,
                sample_id=sample_id,
                where=where,
                intent=intent.strip(),
                **tags,
            )


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        raise InputError(f"{path}: unreadable .npy ({e})") from None


def load_rgb(path: Path) -> np.ndarray:
    """An 8-bit RGB image [H, W, 3] from a file, or a one-line InputError naming it."""
    if not path.exists():
        raise InputError(f"{path}: image file is missing")
    if path.suffix == ".npy":
        arr = _load_npy(path)
        return check_rgb(arr, str(path))
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise InputError(f"{path}: cannot decode the image (corrupt, truncated or not an image)")
    check_rgb(arr, str(path))  # refuses 16-bit, grey and RGBA files, naming the file
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def load_map(path: Path, what: str) -> np.ndarray:
    """A 2-D float32 map: .npy as stored, an image as grey levels scaled to [0, 1]."""
    if not path.exists():
        raise InputError(f"{path}: {what} file is missing")
    if path.suffix == ".npy":
        arr = _load_npy(path)
        if arr.dtype.kind not in "fiub":
            raise InputError(f"{path}: {what}: expected a numeric array, found dtype {arr.dtype}")
        arr = arr.astype(np.float32)
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(f"{path}: cannot decode the {what} image (corrupt or not an image)")
        scale = np.iinfo(raw.dtype).max if raw.dtype.kind in "ui" else 1.0
        arr = raw.astype(np.float32) / scale
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2 or min(arr.shape) < 1:
        raise InputError(f"{path}: {what}: expected a 2-D map [H, W], found shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{path}: {what} has non-finite values")
    return arr


def resize_map(m: np.ndarray, hw: int, *, mask: bool) -> np.ndarray:
    """Squash a map to [hw, hw]: area-average when shrinking, bilinear when enlarging, nearest for masks."""
    if m.shape == (hw, hw):
        return m.astype(bool) if mask else m
    if mask:
        return cv2.resize(m.astype(np.uint8), (hw, hw), interpolation=cv2.INTER_NEAREST).astype(bool)
    shrink = m.shape[0] > hw or m.shape[1] > hw
    return cv2.resize(m, (hw, hw), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def sample_maps(rec: SampleRecord, hw: int) -> tuple[np.ndarray, np.ndarray]:
    """(target float32 [hw, hw], region bool [hw, hw]) of a record."""
    target = resize_map(load_map(rec.affordance, "affordance map"), hw, mask=False)
    if rec.region is not None:
        region = resize_map(load_map(rec.region, "region mask") > 0, hw, mask=True)
    else:
        peak = float(target.max())
        region = target >= 0.5 * peak if peak > 0 else np.zeros_like(target, bool)
    return target.astype(np.float32), region


# --- build -----------------------------------------------------------------------------------


def parse_shard(text: str | None) -> tuple[int, int]:
    if not text:
        return 0, 1
    try:
        i, n = (int(p) for p in text.split("/"))
    except ValueError:
        raise InputError(f"--shard: expected i/n with integers, e.g. 0/4, found {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise InputError(f"--shard: expected 0 <= i < n, found {text!r}")
    return i, n


def in_shard(image_id: str, shard: tuple[int, int]) -> bool:
    # A hash of the id, not the line number: a shard's images stay put when records are appended.
    # (Not crc32: it is linear, and ids differing in one character can all land in one shard.)
    i, n = shard
    return n == 1 or int.from_bytes(hashlib.sha256(image_id.encode("utf-8")).digest()[:8], "little") % n == i


def _group_by_image(records: Iterable[SampleRecord]) -> list[tuple[Path, list[SampleRecord]]]:
    groups: dict[Path, list[SampleRecord]] = {}
    for r in records:
        groups.setdefault(r.image, []).append(r)
    return list(groups.items())


def check_files(records: Sequence[SampleRecord]) -> None:
    """Fail before hours of encoding, not at the first missing file deep into the run."""
    missing = [(r.where, p) for r in records for p in (r.image, r.affordance, r.region) if p is not None and not p.exists()]
    if missing:
        where, p = missing[0]
        more = f" (and {len(missing) - 1} more missing files)" if len(missing) > 1 else ""
        raise InputError(f"{where}: {p}: file is missing{more}")


def build_cache(
    records: Iterable[SampleRecord],
    out: str | os.PathLike,
    *,
    vision: Any,
    text: Any,
    map_hw: int,
    shard_size: int = 256,
    batch: int = 4,
    shard: tuple[int, int] = (0, 1),
    meta: dict[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Encode every record of `shard` not yet in the cache at `out` and append it; returns counts."""
    records = [r for r in records if in_shard(r.image_id, shard)]
    check_files(records)
    shapes = Shapes(vision=tuple(vision.grid), text_dim=int(text.dim), map=(map_hw, map_hw))
    encoders = {"vision": vision.fingerprint, "text": text.fingerprint}
    with CacheWriter(out, encoders=encoders, shapes=shapes, shard_size=shard_size, meta=meta) as writer:
        todo = [r for r in records if r.sample_id not in writer.sample_ids]
        new_texts = sorted({r.instruction for r in todo if not writer.has_instruction(r.instruction)})
        embeddings = dict(zip(new_texts, text.encode(new_texts), strict=True)) if new_texts else {}
        groups = _group_by_image(todo)
        batches = [groups[i : i + batch] for i in range(0, len(groups), batch)]

        def prepare(chunk):
            # Decoding, preprocessing and map loading overlap with the previous batch's forward pass.
            pixels = vision.pixels([load_rgb(path) for path, _ in chunk])
            maps = [[sample_maps(r, map_hw) for r in recs] for _, recs in chunk]
            return pixels, maps

        kill_after = int(os.environ.get(_KILL_AFTER_SAMPLES, "0") or 0)
        added = 0
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(groups), desc=f"cache build {Path(out).name}", unit="img", dynamic_ncols=True, file=sys.stderr, disable=None)
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            future = pool.submit(prepare, batches[0]) if batches else None
            for k, chunk in enumerate(batches):
                pixels, maps = future.result()
                future = pool.submit(prepare, batches[k + 1]) if k + 1 < len(batches) else None
                feats = vision.encode_pixels(pixels)
                for (_, recs), f, rec_maps in zip(chunk, feats, maps, strict=True):
                    for r, (target, region) in zip(recs, rec_maps, strict=True):
                        # An instruction already in the table keeps its row; the embedding is only read for new ones.
                        writer.add(
                            vision=f, instruction=r.instruction, text_embedding=embeddings.get(r.instruction),
                            target=target, region=region, sample_id=r.sample_id, image_id=r.image_id, split=r.split,
                            object_split=r.object_split, instruction_split=r.instruction_split, intent=r.intent,
                        )
                        added += 1
                        if kill_after and added == kill_after:
                            os.kill(os.getpid(), signal.SIGKILL)
                    writer.end_image()  # a full shard is committed before the next image is touched
                if bar is not None:
                    bar.update(len(chunk))
        if bar is not None:
            bar.close()
    return {"added": len(todo), "skipped": len(records) - len(todo), "images": len(groups), "in_shard": len(records)}


# --- merge -----------------------------------------------------------------------------------


def merge_caches(parts: Sequence[str | os.PathLike], out: str | os.PathLike, *, shard_size: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Join caches built with equal fingerprints (e.g. by `--shard i/n` jobs) into a new cache at `out`."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise CacheError(f"{out} exists; merge writes a new cache (remove it or pick another --out)")
    if not parts:
        raise CacheError("merge: expected at least one input cache")
    caches = [FeatureCache(p) for p in parts]
    first = caches[0]
    ids: dict[str, Path] = {}
    for c in caches:
        c.verify()  # a corrupt part must not spread into the merged cache
        for role in ("vision", "text"):
            if c.encoders.get(role) != first.encoders.get(role):
                raise CacheError(
                    f"merge: {c.root}: the {role} encoder fingerprint differs from {first.root}'s "
                    f"({fingerprint_diff(first.encoders.get(role) or {}, c.encoders.get(role) or {})})"
                )
        if c.shapes != first.shapes:
            raise CacheError(f"merge: {c.root}: shapes {c.shapes} differ from {first.root}'s {first.shapes}")
        for s in c.sample_ids():
            if s in ids:
                raise CacheError(f"merge: sample {s!r} is in both {ids[s]} and {c.root} (were the parts built with the same --shard?)")
            ids[s] = c.root
    size = shard_size or max([sh["count"] for c in caches for sh in c.manifest["shards"]] or [256])
    meta = {"merged_from": [{"path": str(c.root), "samples": c.count, "meta": c.manifest.get("meta", {})} for c in caches]}
    samples = (sample for c in caches for sample in c.iter_samples())
    return write_new_cache(out, samples, encoders=first.encoders, shapes=first.shapes, shard_size=size, meta=meta,
                           total=len(ids), desc="cache merge", progress=progress)
