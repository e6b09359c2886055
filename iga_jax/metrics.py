"""Affordance-grounding metrics (numpy only, so the robot side and reports can use them).

All functions take per-sample maps [H, W] or batches [B, H, W]:
  pred   : the predicted spatial distribution P_A (softmax of the logits; see DESIGN.md)
  target : the ground-truth map (any non-negative scale; normalised here)
  region : the ground-truth region as a boolean mask (the instructed part)

KLD, SIM and NSS follow the saliency / affordance-grounding conventions (AGD20K, LOCATE):
KLD = sum G log(eps + G / (P + eps)), SIM = sum min(G, P), NSS = mean over the region of the
standardised prediction.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

EPS = 1e-12


def _normalize(m: np.ndarray) -> np.ndarray:
    m = np.maximum(np.asarray(m, np.float64), 0.0)
    total = m.sum(axis=(-2, -1), keepdims=True)
    uniform = np.full_like(m, 1.0 / (m.shape[-1] * m.shape[-2]))
    return np.where(total > EPS, m / np.maximum(total, EPS), uniform)


def softmax_map(logits: np.ndarray) -> np.ndarray:
    """Spatial softmax of logits [..., H, W]."""
    z = np.asarray(logits, np.float64)
    z = z - z.max(axis=(-2, -1), keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=(-2, -1), keepdims=True)


def kld(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    g, p = _normalize(target), _normalize(pred)
    return (g * np.log(EPS + g / (p + EPS))).sum(axis=(-2, -1))


def sim(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.minimum(_normalize(pred), _normalize(target)).sum(axis=(-2, -1))


def nss(pred: np.ndarray, region: np.ndarray) -> np.ndarray:
    p = np.asarray(pred, np.float64)
    mu = p.mean(axis=(-2, -1), keepdims=True)
    sd = p.std(axis=(-2, -1), keepdims=True)
    z = (p - mu) / np.maximum(sd, EPS)
    r = np.asarray(region, bool)
    n = r.sum(axis=(-2, -1))
    return np.where(n > 0, (z * r).sum(axis=(-2, -1)) / np.maximum(n, 1), 0.0)


def argmax_pixel(pred: np.ndarray) -> np.ndarray:
    """(row, col) of the maximum of each map: [..., H, W] -> [..., 2]."""
    p = np.asarray(pred)
    flat = p.reshape(*p.shape[:-2], -1).argmax(axis=-1)
    return np.stack(np.unravel_index(flat, p.shape[-2:]), axis=-1)


def top1_hit(pred: np.ndarray, region: np.ndarray) -> np.ndarray:
    """1.0 where the argmax pixel of the prediction lies inside the ground-truth region."""
    r = np.asarray(region, bool)
    rc = argmax_pixel(pred).reshape(-1, 2)
    rr = r.reshape(-1, *r.shape[-2:])
    hits = rr[np.arange(len(rc)), rc[:, 0], rc[:, 1]]
    return hits.reshape(r.shape[:-2]).astype(np.float64)


def total_variation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Half the L1 distance between two normalised maps, in [0, 1]."""
    return 0.5 * np.abs(_normalize(a) - _normalize(b)).sum(axis=(-2, -1))


PAIR_CHUNK = 128  # instruction_sensitivity's pairs per gather: bounded memory, same sums


def instruction_sensitivity(
    pred: np.ndarray, target: np.ndarray, image_ids: Sequence[str]
) -> dict[str, float]:
    """How much the prediction moves when only the instruction changes, against the ground truth.

    For every pair of samples that share an image but not a target map, it compares the total
    variation between the two predictions with that between the two ground-truth maps.
    `score` = mean TV(pred) / mean TV(gt): 1 means the prediction moves as much as the labels
    do, 0 means the instruction is ignored. `argmax_moves` is the share of pairs whose argmax
    pixels differ. NaN (and pairs=0) when no image has two instructions.
    """
    by_image: dict[str, list[int]] = {}
    for i, img in enumerate(image_ids):
        by_image.setdefault(str(img), []).append(i)
    pairs = [(a, b) for idx in by_image.values() for k, a in enumerate(idx) for b in idx[k + 1 :]]
    pairs = [(a, b) for a, b in pairs if total_variation(target[a], target[b]) > 1e-6]
    if not pairs:
        return {"score": float("nan"), "pred_tv": float("nan"), "gt_tv": float("nan"), "argmax_moves": float("nan"), "pairs": 0}
    ia, ib = np.array(pairs).T
    # Summed over chunks of pairs: gathering all pairs at once held 4+ float64 copies of
    # [pairs, H, W] (1446 pairs of 96x96 maps on the demo's val split: ~0.7 GB at the end of
    # every training run, its peak anonymous memory, as benchmarks/peak_memory.py measures it).
    pred_tv = gt_tv = moves = 0.0
    for s in range(0, len(ia), PAIR_CHUNK):
        a, b = ia[s : s + PAIR_CHUNK], ib[s : s + PAIR_CHUNK]
        pred_tv += float(total_variation(pred[a], pred[b]).sum())
        gt_tv += float(total_variation(target[a], target[b]).sum())
        moves += float((argmax_pixel(pred[a]) != argmax_pixel(pred[b])).any(axis=-1).sum())
    pred_tv, gt_tv, moves = pred_tv / len(ia), gt_tv / len(ia), moves / len(ia)
    return {"score": pred_tv / max(gt_tv, EPS), "pred_tv": pred_tv, "gt_tv": gt_tv, "argmax_moves": moves, "pairs": len(pairs)}


def summarize(pred: np.ndarray, target: np.ndarray, region: np.ndarray, image_ids: Sequence[str]) -> dict[str, float]:
    """All metrics over a split; `pred` is the predicted distribution [N, H, W]."""
    sens = instruction_sensitivity(pred, target, image_ids)
    return {
        "n": int(len(pred)),
        "kld": float(kld(pred, target).mean()),
        "sim": float(sim(pred, target).mean()),
        "nss": float(nss(pred, region).mean()),
        "top1_hit": float(top1_hit(pred, region).mean()),
        "instruction_sensitivity": sens["score"],
        "argmax_moves_with_instruction": sens["argmax_moves"],
        "sensitivity_pairs": sens["pairs"],
    }
