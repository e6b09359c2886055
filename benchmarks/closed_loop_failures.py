"""Where a closed-loop method acted: the target's instructed part, another part, another object, the table.

    python benchmarks/closed_loop_failures.py --results REPORT/results.json --eval-data EVAL_SCENES [--method iganet]

`iga eval sim` records, per task, the pixel the controller acted on (`target_chosen.peak_px`).
This looks that pixel up in the evaluation scene's instance and part masks and counts, per method,
where it fell and how often the task succeeded there; then it lists the wrong-object cases as
"target category -> category acted on | instruction". It separates grounding errors (the map on
another object) from action errors (the map on the right part, the grasp or push failing), which
is what decides whether a better model or a better action rule is the next step.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # this checkout's iga_jax

from iga_jax.data.dataset import Dataset  # noqa: E402
from iga_jax.data.records import SceneRecord  # noqa: E402
from iga_jax.errors import IgaError  # noqa: E402


def instance_labels(scene: SceneRecord) -> np.ndarray:
    """[H, W] int: the id of the object at each pixel, 0 on the table."""
    labels = None
    for o in scene.objects:
        m = scene.load_mask(o.id)
        labels = np.zeros(m.shape, np.int32) if labels is None else labels
        labels[m] = o.id
    return labels


def where(task: dict, scene: SceneRecord, labels: np.ndarray) -> tuple[str, int]:
    """Where the task's acted-on pixel fell, and the object id there (0: table, -1: no pixel)."""
    peak = (task.get("target_chosen") or {}).get("peak_px")
    if peak is None:
        return "refused (no pixel)", -1
    x, y = int(peak[0]), int(peak[1])
    hit = int(labels[y, x])
    if hit == 0:
        return "table", 0
    if hit != task["target"]:
        return "another object", hit
    on_part = task["part"] in scene.object(hit).part_paths and scene.load_mask(hit, task["part"])[y, x]
    return ("instructed part" if on_part else "another part of the target"), hit


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", required=True, help="results.json written by 'iga eval sim --report'")
    p.add_argument("--eval-data", required=True, help="the evaluation-scene dataset that run used (its scenes/eval-N/)")
    p.add_argument("--method", default=None, help="only this method (default: every method in the file)")
    a = p.parse_args()
    try:
        results = json.loads(Path(a.results).read_text())["results"]
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"closed_loop_failures: {a.results}: expected an 'iga eval sim' results.json with 'results', found {e}")
    try:
        data = Dataset(a.eval_data)
    except IgaError as e:
        sys.exit(f"closed_loop_failures: {e}")
    scene = functools.cache(lambda n: data.scene(f"eval-{n}"))
    labels = functools.cache(lambda n: instance_labels(scene(n)))
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    wrong: list[str] = []
    for t in results:
        if a.method and t["method"] != a.method:
            continue
        sc = scene(t["scene"])
        place, hit = where(t, sc, labels(t["scene"]))
        counts[t["method"]][(place, bool(t["success"]))] += 1
        if place == "another object":
            wrong.append(f"{t['method']}: scene {t['scene']}: {sc.object(t['target']).category} -> "
                         f"{sc.object(hit).category} | {t['instruction']} | {'success' if t['success'] else 'failure'}")
    for method, c in counts.items():
        print(f"## {method}\n\n| acted on | tasks | succeeded |\n|---|---|---|")
        for place in ("instructed part", "another part of the target", "another object", "table", "refused (no pixel)"):
            n = c[(place, True)] + c[(place, False)]
            if n:
                print(f"| {place} | {n} | {c[(place, True)]} |")
        print()
    print("\n".join(wrong))


if __name__ == "__main__":
    main()
