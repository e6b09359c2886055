"""The feature cache: frozen-encoder outputs computed once, read by training (numpy only).

    format.py   the on-disk layout (v2: vision features once per image), names, fingerprints, digests
    reader.py   FeatureCache: open, check, verify, memmapped random and batched reads
    writer.py   CacheWriter: resumable, atomic, shard by shard
    migrate.py  v1 -> v2 (`iga cache migrate`)

The grain adapter over a cache is in data/loader.py.
"""

from iga_jax.cache.format import (
    FORMAT,
    META_FIELDS,
    SPLITS,
    TAG_FIELDS,
    TAGS,
    UNKNOWN,
    VERSION,
    Shapes,
    fingerprint,
    group_name,
    manifest_digest,
)
from iga_jax.cache.reader import FeatureCache
from iga_jax.cache.writer import CacheWriter

__all__ = [
    "FORMAT", "META_FIELDS", "SPLITS", "TAG_FIELDS", "TAGS", "UNKNOWN", "VERSION",
    "CacheWriter", "FeatureCache", "Shapes", "fingerprint", "group_name", "manifest_digest",
]
