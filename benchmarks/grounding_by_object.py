"""Where a trained run's map peaks, per target model: offline top-1 on the instructed part, and how
often the peak lands on another object or on the table, with the most frequent confusions. This is
the evidence behind "which held-out objects fail" in docs/QUALITY.md ("The training levers, ranked").

  PYTHONPATH=$PWD python benchmarks/grounding_by_object.py --run NAME=RUN [--run NAME=RUN ...] \\
      --cache d1=CACHE_DRAW1 --cache d2=CACHE_DRAW2 [--extra paper=CACHE_PAPER] [--json OUT.json]

Each cache's scenes are found through its manifest (`meta.data`, the dataset it was built from);
`--cache NAME=CACHE@DATASET` names the dataset where it has moved. Caches given with --cache are
pooled (development draws only: never a report draw's cache for a decision); --extra caches are
reported on their own. The peak is the map's argmax on the cache's map grid; an object "holds" it
when its instance mask, resized to that grid (nearest), covers the peak's cell.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from shape_variation_ablation import _named as parse_named  # noqa: E402  one NAME=PATH parser and one predictor for both
from shape_variation_ablation import predict_cache  # noqa: E402


def scenes_dir(cache_arg: str) -> tuple[Path, Path]:
    """(cache dir, the scenes folder of the dataset it was built from)."""
    cache, _, data = cache_arg.partition("@")
    manifest = Path(cache) / "manifest.json"
    if not manifest.is_file():
        raise SystemExit(f"{cache}: not a feature cache (no manifest.json)")
    if not data:
        data = (json.loads(manifest.read_text()).get("meta") or {}).get("data") or ""
    ds = Path(data) / "dataset.json"
    if not ds.is_file():
        raise SystemExit(f"{cache}: its dataset {data or '(not recorded)'} has no dataset.json; name it with CACHE@DATASET")
    return Path(cache), Path(data) / json.loads(ds.read_text()).get("scenes_dir", "scenes")


def object_at(scene: dict, scene_dir: Path, yx: tuple[int, int], hw: tuple[int, int], masks: dict) -> dict | None:
    """The scene object whose instance mask covers cell `yx` of an `hw` grid (the last one drawn wins), or None."""
    import cv2

    hit = None
    for o in scene["objects"]:
        key = (str(scene_dir), o["mask"], hw)
        if key not in masks:
            m = cv2.imread(str(scene_dir / o["mask"]), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise SystemExit(f"{scene_dir / o['mask']}: unreadable instance mask")
            masks[key] = cv2.resize(m, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST) > 0
        if masks[key][yx]:
            hit = o
    return hit


def peaks(model, cfg, run: str, cache_dir: Path, scenes: Path) -> list[dict]:
    """One row per sample: target model, its split, top-1 hit, what holds the peak."""
    from iga_jax import metrics

    d = predict_cache(model, cfg, run, str(cache_dir))
    hit = metrics.top1_hit(d["pred"], d["region"])
    hw = d["pred"].shape[1:]
    rows, masks, scene_json = [], {}, {}
    for i, sid in enumerate(d["sample_id"]):
        scene_id, task_id = str(sid).rsplit("/", 1)
        if scene_id not in scene_json:
            scene_json[scene_id] = json.loads((scenes / scene_id / "scene.json").read_text())
        sc = scene_json[scene_id]
        task = next(t for t in sc["tasks"] if t["id"] == task_id)
        target = next(o for o in sc["objects"] if o["id"] == task["target"])
        yx = np.unravel_index(int(np.argmax(d["pred"][i])), hw)
        on = object_at(sc, scenes / scene_id, yx, hw, masks)
        rows.append({"model": target["model"], "split": target["split"], "hit": bool(hit[i]),
                     "peak_on": "table" if on is None else ("target" if on["id"] == target["id"] else on["model"])})
    return rows


def tally(rows: list[dict]) -> dict:
    per: dict[str, dict] = {}
    for r in rows:
        p = per.setdefault(r["model"], {"split": r["split"], "n": 0, "hit": 0, "other_object": 0, "table": 0})
        p["n"] += 1
        p["hit"] += r["hit"]
        p["other_object"] += r["peak_on"] not in ("target", "table")
        p["table"] += r["peak_on"] == "table"
    conf = collections.Counter((r["model"], r["peak_on"]) for r in rows if r["peak_on"] != "target")
    split = {s: [sum(r["hit"] for r in rows if r["split"] == s), sum(r["split"] == s for r in rows)] for s in ("seen", "unseen")}
    return {"per_model": per, "confusions": [[a, b, n] for (a, b), n in conf.most_common(12)], "split": split}


def markdown(name: str, t: dict) -> str:
    lines = [f"### {name}", "", "| target model | split | n | top-1 | peak on another object | peak on the table |", "|---|---|---|---|---|---|"]
    for m, p in sorted(t["per_model"].items(), key=lambda kv: (kv[1]["split"], kv[0])):
        lines.append(f"| {m} | {p['split']} | {p['n']} | {p['hit'] / p['n']:.2f} | {p['other_object']} | {p['table']} |")
    sp = t["split"]
    lines += ["", "seen " + (f"{sp['seen'][0]}/{sp['seen'][1]}" if sp["seen"][1] else "-") + ", unseen "
              + (f"{sp['unseen'][0]}/{sp['unseen'][1]}" if sp["unseen"][1] else "-") + ". Confusions (target → where the peak was): "
              + ", ".join(f"{a} → {b} ({n})" for a, b, n in t["confusions"]), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="per target model: offline top-1 and where the map's peak lands")
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN: a run directory of 'iga train' (repeatable)")
    ap.add_argument("--cache", action="append", required=True, help="NAME=CACHE[@DATASET]: an evaluation cache, pooled (repeatable)")
    ap.add_argument("--extra", action="append", default=[], help="NAME=CACHE[@DATASET]: reported on its own, not pooled (the paper scenes)")
    ap.add_argument("--json", help="also write the tallies here")
    a = ap.parse_args(argv)
    runs, pooled, extra = parse_named(a.run, "--run"), parse_named(a.cache, "--cache"), parse_named(a.extra, "--extra")
    caches = {n: scenes_dir(c) for n, c in {**pooled, **extra}.items()}
    from iga_jax.errors import IgaError
    from iga_jax.train.evaluate import load_run

    out: dict[str, dict] = {}
    for rname, run in runs.items():
        try:
            cfg, model, step = load_run(run)
            rows = {c: peaks(model, cfg, run, *caches[c]) for c in caches}
        except IgaError as e:
            raise SystemExit(f"{rname}: {e}") from None
        out[rname] = {"step": step, "pooled": tally([r for c in pooled for r in rows[c]]), **{c: tally(rows[c]) for c in extra}}
        print(markdown(f"{rname} (step {step}), pooled over {', '.join(pooled)}", out[rname]["pooled"]))
        for c in extra:
            print(markdown(f"{rname} (step {step}), {c}", out[rname][c]))
    if a.json:
        from iga_jax import io

        io.atomic_write_json(Path(a.json), out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
