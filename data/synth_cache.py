"""A synthetic feature cache in the real shapes, carrying a learnable instruction-dependent task.

    iga cache synth --config tiny --out /tmp/cache

Each "image" is a grid of background patch features holding two objects of different
categories. An object covers `parts` adjacent blocks of patches (e.g. handle, body); a patch of
part k of an object of category c carries `cat[c] + part[k]` on top of the noise. Each image
gets two instructions naming different (category, part) targets, with paraphrase variants
whose embeddings are `text[c, k]` plus per-variant noise. The ground truth is the instructed
part's block at map resolution, Gaussian-smoothed.

Only the instruction tells the two targets on one image apart, so a decoder without language
fusion cannot beat chance, while the Hadamard-conditioned one can solve it: the test of the
conditioning in tests/test_train_smoke.py rests on this. It stays for CI after real encoders
exist (iga_jax/encoders), because it needs no weights.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from iga_jax.cache import CacheWriter, Shapes, fingerprint
from iga_jax.config import Config

VARIANTS_TRAIN = 3  # paraphrase variants seen in train; val also uses one more, unseen variant
_PART_NAMES = ("handle", "body", "spout", "lid")
_VERBS = ("pick up", "grab", "take", "hold")


def _instruction(cat: int, part: int, variant: int) -> str:
    return f"{_VERBS[variant % len(_VERBS)]} the {_PART_NAMES[part % len(_PART_NAMES)]} of object {cat} (v{variant})"


def _place(rng: np.random.Generator, hw: int, block: int, parts: int, taken: np.ndarray) -> tuple[int, int, bool] | None:
    """Top-left (row, col) and orientation of an object of `parts` blocks, not touching `taken`."""
    for _ in range(200):
        vertical = bool(rng.integers(2))
        h, w = (block * parts, block) if vertical else (block, block * parts)
        r, c = int(rng.integers(0, hw - h + 1)), int(rng.integers(0, hw - w + 1))
        # A one-patch margin keeps the two objects' smoothed maps apart.
        if not taken[max(r - 1, 0) : r + h + 1, max(c - 1, 0) : c + w + 1].any():
            taken[r : r + h, c : c + w] = True
            return r, c, vertical
    return None


def _part_mask(hw: int, block: int, r: int, c: int, vertical: bool, part: int) -> np.ndarray:
    m = np.zeros((hw, hw), bool)
    rr, cc = (r + part * block, c) if vertical else (r, c + part * block)
    m[rr : rr + block, cc : cc + block] = True
    return m


def build_synthetic_cache(cfg: Config, out: str | Path, *, seed: int | None = None, progress: bool = False) -> Path:
    """Write a synthetic cache for `cfg.model`'s shapes; returns its path."""
    m, d = cfg.model, cfg.data
    seed = d.synth_seed if seed is None else seed
    rng = np.random.default_rng(seed)
    hw, dv, dt, up = m.feat_hw, m.feat_dim, m.text_dim, m.map_hw // m.feat_hw
    block = max(1, hw // 12)  # 1 patch per part at 8x8, 2x2 at 24x24
    cats, parts = d.synth_categories, d.synth_parts
    if cats < 2:
        raise ValueError("data.synth_categories must be >= 2 (each image holds two categories)")

    # Prototypes are unit-variance per channel; the noise is weaker so the task is learnable.
    cat_proto = rng.normal(0, 1, (cats, dv)).astype(np.float32)
    part_proto = rng.normal(0, 1, (parts, dv)).astype(np.float32)
    text_proto = rng.normal(0, 1, (cats, parts, dt)).astype(np.float32)
    text_noise = rng.normal(0, 0.3, (cats, parts, VARIANTS_TRAIN + 1, dt)).astype(np.float32)

    fp_common = {"weights_id": f"synthetic-seed{seed}", "weights_sha256": "", "preprocessing": {}}
    encoders = {
        "vision": fingerprint("synthetic", input_size=[hw, hw], output_shape=[hw, hw, dv], output_dtype="float16", **fp_common),
        "text": fingerprint("synthetic", input_size=None, output_shape=[dt], output_dtype="float32", **fp_common),
    }
    shapes = Shapes(vision=(hw, hw, dv), text_dim=dt, map=(m.map_hw, m.map_hw))
    sigma = max(up / 2.0, 0.5)
    plan = [("train", d.synth_train), ("val", d.synth_val)]
    total = sum(n for _, n in plan)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="synth cache", unit="sample", disable=None)
    with CacheWriter(out, encoders=encoders, shapes=shapes, shard_size=d.shard_size, meta={"generator": "synthetic", "seed": seed}) as w:
        for split, n in plan:
            variants = VARIANTS_TRAIN if split == "train" else VARIANTS_TRAIN + 1
            made, image = 0, 0
            while made < n:
                taken = np.zeros((hw, hw), bool)
                obj_cats = rng.choice(cats, size=2, replace=False)
                places = [_place(rng, hw, block, parts, taken) for _ in obj_cats]
                if any(p is None for p in places):
                    continue
                feats = rng.normal(0, 0.5, (hw, hw, dv)).astype(np.float32)
                for cat, (r, c, vert) in zip(obj_cats, places, strict=True):
                    for k in range(parts):
                        feats[_part_mask(hw, block, r, c, vert, k)] += cat_proto[cat] + part_proto[k]
                # Two different targets on one image: the pair the sensitivity metric compares.
                targets = rng.choice(2 * parts, size=2, replace=False)
                image_id = f"{split}-{image:06d}"
                for t in targets[: n - made]:
                    obj, part = divmod(int(t), parts)
                    cat = int(obj_cats[obj])
                    r, c, vert = places[obj]
                    region_feat = _part_mask(hw, block, r, c, vert, part)
                    region = cv2.resize(region_feat.astype(np.uint8), (m.map_hw, m.map_hw), interpolation=cv2.INTER_NEAREST).astype(bool)
                    target = cv2.GaussianBlur(region.astype(np.float32), (0, 0), sigma)
                    target /= target.max()
                    v = int(rng.integers(variants))
                    emb = text_proto[cat, part] + text_noise[cat, part, v]
                    w.add(
                        vision=feats,
                        instruction=_instruction(cat, part, v),
                        text_embedding=emb / np.linalg.norm(emb),
                        target=target,
                        region=region,
                        sample_id=f"{image_id}-t{int(t)}",
                        image_id=image_id,
                        split=split,
                        # Every category is in train; the extra paraphrase variant of val is not.
                        object_split="seen",
                        instruction_split="unseen" if v >= VARIANTS_TRAIN else "seen",
                    )
                    made += 1
                    if bar is not None:
                        bar.update(1)
                image += 1
    if bar is not None:
        bar.close()
    return Path(out)
