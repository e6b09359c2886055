"""Encoder-fingerprint equality: one rule for "were these features made by the same encoder?".

A fingerprint (iga_jax.cache.fingerprint) names an encoder by spec, weights sha256, input size,
preprocessing and output shape/dtype. The cache writer, `iga cache merge`, a resumed `iga train`,
`iga eval` and `iga export` all refuse to mix two that differ, and say which fields differ.
"""

from __future__ import annotations

from typing import Any


def fingerprint_diff(a: dict[str, Any], b: dict[str, Any]) -> str:
    """The fields in which two fingerprints differ, as "key: a != b; ..." ("identical" when none)."""
    keys = sorted(set(a) | set(b))
    diffs = [f"{k}: {a.get(k)!r} != {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]
    return "; ".join(diffs) if diffs else "identical"


def encoders_differ(a: dict[str, dict], b: dict[str, dict], roles: tuple[str, ...] | None = None) -> tuple[str, str] | None:
    """The first role (of `roles`, default all in either) whose fingerprints differ, with what differs;
    None when every role's fingerprint is equal."""
    for role in roles or tuple(sorted(set(a) | set(b))):
        if a.get(role) != b.get(role):
            return role, fingerprint_diff(a.get(role) or {}, b.get(role) or {})
    return None


def same_weights(fp: dict[str, Any], trained: dict[str, Any]) -> bool:
    """Whether `fp` has the weights `trained` records (True when `trained` records no weights hash)."""
    want = trained.get("weights_sha256")
    return not want or fp.get("weights_sha256") == want
