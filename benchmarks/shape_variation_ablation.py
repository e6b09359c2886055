"""Offline top-1 of trained runs on several evaluation caches, pooled: all, seen and unseen objects,
and per intent (all, seen, unseen), plus seen/unseen per cache. The figures of the shape-variation
ablation (docs/history/2026-12-23-shape-variation.md) come from it.

  PYTHONPATH=$PWD python benchmarks/shape_variation_ablation.py \\
      --run a=RUN_A --run b=RUN_B --cache d1=CACHE_DRAW1 --cache d2=CACHE_DRAW2 --cache d3=CACHE_DRAW3 \\
      [--extra paper=CACHE_PAPER] [--json OUT.json]

Caches given with --cache are pooled (development draws only: never a report draw's cache for a
decision); --extra caches are reported on their own and left out of the pool (the paper scenes,
which earlier recipes were tuned on). Each run is loaded once and predicts every cache.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _named(items: list[str], flag: str) -> dict[str, str]:
    out = {}
    for it in items:
        name, sep, path = it.partition("=")
        if not sep or not name or not path:
            sys.exit(f"{flag} {it!r}: expected NAME=PATH")
        if name in out:
            sys.exit(f"{flag}: the name {name!r} is given twice")
        out[name] = path
    return out


def predict_cache(model, cfg, run: str, cache_dir: str) -> dict[str, np.ndarray]:
    """Probability maps, targets, regions and per-sample tags of every non-empty split of a cache."""
    from iga_jax import metrics
    from iga_jax.cache import FeatureCache
    from iga_jax.train.evaluate import check_encoders, predict

    cache = FeatureCache(cache_dir)
    check_encoders(run, cache)
    m = cfg.model
    cache.check_model(m.feat_hw, m.feat_dim, m.text_dim, m.map_hw, where=f"run {run}")
    parts: dict[str, list[np.ndarray]] = {}
    for split in ("train", "val", "test"):
        if not cache.manifest.get("splits", {}).get(split):
            continue
        out = predict(model, cache, split, cfg.train.eval_batch)
        idx = cache.indices(split)
        cols = {"pred": metrics.softmax_map(out["logits"]), "target": out["target"], "region": out["region"],
                **{f: cache.meta(f)[idx] for f in ("sample_id", "image_id", "split", "object_split", "instruction_split", "intent")}}
        for k, v in cols.items():
            parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def rows(d: dict[str, np.ndarray]) -> dict[str, dict]:
    """{row: {"n", "top1_hit"}}: all, seen, unseen, intent:<x>, and intent:<x>/<seen|unseen>."""
    from iga_jax import metrics

    masks = {"all": np.ones(len(d["pred"]), bool)}
    for s in ("seen", "unseen"):
        masks[s] = d["object_split"] == s
    for name in sorted({str(x) for x in d["intent"].tolist() if x}):
        masks[f"intent:{name}"] = d["intent"] == name
        for s in ("seen", "unseen"):
            masks[f"intent:{name}/{s}"] = (d["intent"] == name) & (d["object_split"] == s)
    out = {}
    for name, m in masks.items():
        if not m.any():
            continue
        summary = metrics.summarize(d["pred"][m], d["target"][m], d["region"][m], d["image_id"][m])
        out[name] = {"n": int(m.sum()), "top1_hit": float(summary["top1_hit"])}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR (an `iga train` run); repeat per arm")
    ap.add_argument("--cache", action="append", required=True, help="NAME=CACHE_DIR pooled into the main figures; repeat per draw")
    ap.add_argument("--extra", action="append", default=[], help="NAME=CACHE_DIR reported alone, not pooled (e.g. the paper scenes)")
    ap.add_argument("--json", default=None, help="write every figure to this JSON file as well")
    args = ap.parse_args(argv)
    runs, caches, extras = _named(args.run, "--run"), _named(args.cache, "--cache"), _named(args.extra, "--extra")
    for name, path in {**runs, **caches, **extras}.items():
        if not Path(path).is_dir():
            sys.exit(f"{name}: {path}: no such directory")

    from iga_jax.train.evaluate import load_run

    result: dict[str, dict] = {}
    for arm, run in runs.items():
        cfg, model, step = load_run(run)
        per = {name: predict_cache(model, cfg, run, path) for name, path in {**caches, **extras}.items()}
        # Image ids repeat across caches (eval-1 in every draw): pooled, each is prefixed with its
        # cache's name so that two draws' images never count as one (sensitivity pairs key on the image).
        pooled = {}
        for k in per[next(iter(caches))]:
            vals = []
            for name in caches:
                v = per[name][k]
                vals.append(np.array([f"{name}/{x}" for x in v.tolist()]) if k == "image_id" else v)
            pooled[k] = np.concatenate(vals)
        result[arm] = {"run": str(run), "step": int(step), "pooled": rows(pooled),
                       "per_cache": {name: {k: v for k, v in rows(d).items() if k in ("all", "seen", "unseen")} for name, d in per.items()}}
    _print(result, list(caches), list(extras))
    if args.json:
        from iga_jax import io

        io.atomic_write_json(args.json, {"caches": caches, "extras": extras, "arms": result})
    return 0


def _cell(r: dict, key: str) -> str:
    return f"{r[key]['top1_hit']:.3f} ({r[key]['n']})" if key in r else "–"


def _print(result: dict, caches: list[str], extras: list[str]) -> None:
    arms = list(result)
    print(f"## Pooled over {', '.join(caches)}: offline top-1 (n)\n")
    print("| row | " + " | ".join(arms) + " |")
    print("|---|" + "---|" * len(arms))
    keys = list(dict.fromkeys(k for a in arms for k in result[a]["pooled"]))
    for k in keys:
        print(f"| {k} | " + " | ".join(_cell(result[a]["pooled"], k) for a in arms) + " |")
    print("\n## Per cache: seen / unseen top-1\n")
    print("| cache | " + " | ".join(f"{a} seen | {a} unseen" for a in arms) + " |")
    print("|---|" + "---|---|" * len(arms))
    for c in [*caches, *extras]:
        print(f"| {c} | " + " | ".join(f"{_cell(result[a]['per_cache'][c], 'seen')} | {_cell(result[a]['per_cache'][c], 'unseen')}" for a in arms) + " |")


if __name__ == "__main__":
    raise SystemExit(main())
