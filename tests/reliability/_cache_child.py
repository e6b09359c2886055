"""A cache build that a test can SIGKILL before or after any one of its file writes.

    python -m tests.reliability._cache_child OUT N [KILL_AT]

Appends N deterministic samples (two per image, features from the image's index; a new instruction every
third sample, so the text table grows between shards) to the cache OUT through CacheWriter,
skipping the ones already committed, as a resumed `iga cache build` does. KILL_AT=k SIGKILLs
this process just before its k-th write (atomic file write or shard-directory rename); k<0
kills just after the |k|-th. Prints the number of writes it made.
"""

from __future__ import annotations

import os
import signal
import sys

import numpy as np

from iga_jax import io
from iga_jax.cache import CacheWriter, Shapes, fingerprint

SHAPES = Shapes(vision=(2, 2, 4), text_dim=3, map=(4, 4))
SHARD = 4
FP = {
    role: fingerprint("test", weights_id="x", weights_sha256="", input_size=None, preprocessing={}, output_shape=[1], output_dtype="float32")
    for role in ("vision", "text")
}


def sample(i: int) -> dict:
    rng = np.random.default_rng(i)
    instr = f"instruction {i // 3}"
    return {
        # Two samples per image, sharing its features (the writer refuses an image id with two).
        "vision": np.random.default_rng(10**6 + i // 2).normal(size=SHAPES.vision).astype(np.float32),
        "instruction": instr,
        "text_embedding": np.full(3, i // 3, np.float32),
        "target": rng.random(SHAPES.map).astype(np.float32),
        "region": rng.random(SHAPES.map) > 0.5,
        "sample_id": f"s{i:05d}",
        "image_id": f"img{i // 2:05d}",
        "split": "val" if i % 5 == 4 else "train",
    }


def _instrument(kill_at: int) -> list[int]:
    count = [0]

    def wrap(fn):
        def inner(*a, **k):
            count[0] += 1
            if count[0] == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            out = fn(*a, **k)
            if count[0] == -kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return out

        return inner

    for name in ("atomic_save_npy", "atomic_write_json", "atomic_replace_dir"):
        setattr(io, name, wrap(getattr(io, name)))
    return count


def main(argv: list[str]) -> int:
    out, n = argv[0], int(argv[1])
    count = _instrument(int(argv[2]) if len(argv) > 2 else 0)
    with CacheWriter(out, encoders=FP, shapes=SHAPES, shard_size=SHARD) as w:
        for i in range(n):
            s = sample(i)
            if s["sample_id"] not in w.sample_ids:
                w.add(**s)
    print(count[0])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
