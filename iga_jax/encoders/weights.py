"""Where encoder weights live and how they are identified: file hashes and the local model home."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

from iga_jax import io


def home() -> Path:
    """Where generated (random-weight) checkpoints are saved: $IGA_HOME, else ~/.cache/iga-jax."""
    return Path(os.environ.get("IGA_HOME") or Path.home() / ".cache" / "iga-jax")


def hash_files(root: Path, patterns: Iterable[str]) -> str:
    """sha256 over (relative path, sha256 of contents) of the files under `root` matching `patterns`.

    Paths are relative, so a copy of the same weights in another directory hashes the same.
    """
    files = sorted({p for pat in patterns for p in root.glob(pat) if p.is_file()})
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + io.sha256_file(p).encode() + b"\n")
    return h.hexdigest()


def looks_like_path(target: str) -> bool:
    """A local path rather than a hub id: absolute, relative with ./ or ../, ~, or an existing path."""
    return target.startswith(("/", "./", "../", "~")) or os.path.exists(target)
