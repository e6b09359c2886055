"""Atomic file writes and hashing: every artefact is written to a temporary name, then renamed.

A reader therefore sees either the old file or the complete new one, never a half-written
file, even if the writer is killed with SIGKILL or the disk fills up mid-write.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax.errors import DiskFullError, IgaError

_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written")  # numpy's tofile on a full disk (no errno)
_NEARLY_FULL = 1 << 20


def _free_bytes(path: str | os.PathLike) -> int | None:
    p = Path(path)
    probe = next((q for q in (p, *p.parents) if q.exists()), Path("/"))
    try:
        return shutil.disk_usage(probe).free
    except OSError:
        return None


def is_disk_full(e: BaseException, path: str | os.PathLike | None = None) -> bool:
    """Whether `e` (or anything in its cause/context chain) is an out-of-space error.

    Libraries that write in their own threads (orbax, tensorstore) re-raise ENOSPC as other
    exception types, and numpy reports a short write without an errno, so the message is
    checked as well as errno; with `path`, a failed write on a filesystem with under 1 MB free
    counts too.
    """
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        msg = str(e)
        if isinstance(e, OSError) and e.errno in _NO_SPACE:
            return True
        if "No space left on device" in msg or "Disk quota exceeded" in msg or _SHORT_WRITE.search(msg):
            return True
        if path is not None and (isinstance(e, OSError) or "write" in msg.lower()):
            free = _free_bytes(path)
            if free is not None and free < _NEARLY_FULL:
                return True
        e = e.__cause__ or e.__context__
    return False


def disk_full_error(path: str | os.PathLike, what: str = "writing") -> DiskFullError:
    """A one-line DiskFullError naming the path and the space left on its filesystem."""
    p = Path(path)
    free = _free_bytes(p)
    room = f"{free / 1e6:.1f} MB free" if free is not None else "free space unknown"
    return DiskFullError(f"disk full {what} {p} ({room} on its filesystem); the previous files there are unchanged")


@contextlib.contextmanager
def no_space_as_error(path: str | os.PathLike, what: str = "writing") -> Iterator[None]:
    """Turn an out-of-space error inside the block into a DiskFullError naming `path`."""
    try:
        yield
    except DiskFullError:
        raise
    except Exception as e:
        if is_disk_full(e, path):
            raise disk_full_error(path, what) from None
        raise


def read_json(path: str | os.PathLike, error: type[IgaError] = IgaError, *, name: str | None = None, expect: type | None = None,
              missing: str = "no such file", hint: str = "") -> Any:
    """The JSON document at `path`, or `error` with one line naming it (`name`, default the path):
    "<name>: no such file", "<name>: not valid JSON (<why>)<hint>", "<name>: expected a JSON object".

    `expect` (dict or list) refuses another top-level type; `hint` says what to do about a broken file."""
    p = Path(path)
    where = name or str(p)
    try:
        data = p.read_bytes()
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise error(f"{where}: {missing}") from None
    return parse_json(data, error, where, expect=expect, hint=hint)


def parse_json(data: bytes | str, error: type[IgaError], where: str, *, expect: type | None = None, hint: str = "") -> Any:
    """`read_json` for bytes already in hand (a request body, a card whose text is also hashed)."""
    try:
        doc = json.loads(data.decode("utf-8") if isinstance(data, bytes) else data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise error(f"{where}: not valid JSON ({e}){hint}") from None
    if expect is not None and not isinstance(doc, expect):
        raise error(f"{where}: expected a JSON {'object' if expect is dict else 'list'}, found {type(doc).__name__}")
    return doc


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def file_entry(path: str | os.PathLike) -> dict[str, Any]:
    """{sha256, bytes} of a file: how a bundle card, a checkpoint seal and a cache manifest list it."""
    p = Path(path)
    return {"sha256": sha256_file(p), "bytes": p.stat().st_size}


def verify_entry(path: str | os.PathLike, entry: dict[str, Any], error: type[IgaError], where: str, name: str, *,
                 recorded: str = "expected", fix: str = "") -> None:
    """Refuse a file that is missing, or whose size or sha256 differ from its `file_entry`, with one
    line: "<where>: file <name> is missing", "... has N bytes, <recorded> M", "...: sha256 mismatch"."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{where}: file {name} is missing{fix}")
    size = p.stat().st_size
    if size != entry.get("bytes"):
        raise error(f"{where}: file {name} has {size} bytes, {recorded} {entry.get('bytes')} (truncated or altered){fix}")
    digest = sha256_file(p)
    if digest != entry.get("sha256"):
        raise error(f"{where}: file {name}: sha256 mismatch ({recorded} {str(entry.get('sha256'))[:12]}…, found {digest[:12]}…){fix}")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sweep_stale(directory: str | os.PathLike) -> int:
    """Remove what a SIGKILLed writer leaves in `directory`: half-written `.tmp-*` folders and
    `.<name>.<rand>.tmp` files of the atomic writers here. Returns how many were removed.

    A kill between mkstemp and os.replace can't clean up after itself, so every resumable
    job sweeps its output folders before it starts again."""
    directory = Path(directory)
    if not directory.is_dir():
        return 0
    n = 0
    for stale in directory.iterdir():
        name = stale.name
        if stale.is_dir() and name.startswith(".tmp-"):
            shutil.rmtree(stale, ignore_errors=True)
            n += 1
        elif stale.is_file() and name.startswith(".") and name.endswith(".tmp"):
            stale.unlink(missing_ok=True)
            n += 1
    return n


def _atomic_write(path: Path, write: Any) -> None:
    """`write(f)` into a temporary file beside `path`, fsync, then rename it over `path`."""
    with no_space_as_error(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    _atomic_write(Path(path), lambda f: f.write(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def atomic_save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """np.save through a temporary file (never pickles: object arrays are refused)."""
    array = np.asarray(array)
    if array.dtype.hasobject:
        raise TypeError(f"{path}: refusing to save an object array (it would need pickle)")
    _atomic_write(Path(path), lambda f: np.save(f, array, allow_pickle=False))


@contextlib.contextmanager
def staged_dir(final: str | os.PathLike) -> Iterator[Path]:
    """A fresh temporary directory beside `final` to write a whole directory into. On a clean exit
    it replaces `final` atomically (atomic_replace_dir); on an error it is removed. A SIGKILL
    leaves a `.tmp-<name>-*` folder, which `sweep_stale` removes."""
    final = Path(final)
    with no_space_as_error(final):
        final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}-", dir=final.parent))
    try:
        yield tmp
        atomic_replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_replace_dir(tmp_dir: Path, final: Path) -> None:
    """Move a fully written temporary directory to its final name (replacing any old one)."""
    if final.exists():
        trash = final.with_name(f".trash-{final.name}-{os.getpid()}")
        os.replace(final, trash)
        os.replace(tmp_dir, final)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp_dir, final)
    _fsync_dir(final.parent)
