"""What `iga data synth --appearance strong` changes, measured on the same scenes drawn both ways.

    .venv/bin/python benchmarks/appearance_stats.py [--scenes 24] [--size 320x240] [--seed 0] [--sheet OUT.png]

Scene i of seed S is generated with appearance default and strong, alternately in one process
(ABAB, so load drifts hit both alike). Prints per appearance: seconds per scene (median), how often
a labelled object's part colour is worn by another body of the scene (another object or a
distractor: colour does not name the object), how often a distractor wears a target's colour, how
often a part differs in colour from its object's first part, how many parts carry a texture; and
over both: how many scenes have identical labels (every mask, part mask, affordance map and depth
file byte for byte, and the same scene.json), and the mean absolute RGB difference. --sheet writes
the first 4 scenes, default above strong.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def colour_stats(spec: dict) -> dict[str, list[int]]:
    """Counts [hits, of] for one scene's spec."""
    bodies = spec["bodies"]
    labelled = [b for b in bodies if not b.get("distractor") and b.get("colours")]

    def worn(b: dict) -> set[tuple]:
        if b.get("colours"):
            return {tuple(round(x, 3) for x in c[:3]) for c in b["colours"].values()}
        if "rgba" in b:
            return {tuple(round(x, 3) for x in c[:3]) for c in b["rgba"].values()}
        return set()

    out = {"part colour worn by another body": [0, 0], "distractor in a target's colour": [0, 0],
           "part colour differs from its object's first part": [0, 0], "parts with a texture": [0, 0]}
    for b in labelled:
        others = set().union(*(worn(o) for o in bodies if o is not b))
        cols = list(b["colours"].values())
        for c in cols:
            out["part colour worn by another body"][0] += tuple(round(x, 3) for x in c[:3]) in others
            out["part colour worn by another body"][1] += 1
        for c in cols[1:]:
            out["part colour differs from its object's first part"][0] += c != cols[0]
            out["part colour differs from its object's first part"][1] += 1
        out["parts with a texture"][0] += len(b["textures"])
        out["parts with a texture"][1] += len(b["links"])
    targets = set().union(*(worn(b) for b in labelled)) if labelled else set()
    for b in bodies:
        if b.get("distractor"):
            out["distractor in a target's colour"][0] += bool(worn(b) & targets)
            out["distractor in a target's colour"][1] += 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sheet", default=None)
    a = ap.parse_args()
    import os

    import cv2
    import numpy as np

    from iga_jax.data.sim import scene as S

    w, h = (int(x) for x in a.size.split("x"))
    pb = S.connect()
    times: dict[str, list[float]] = {"default": [], "strong": []}
    stats: dict[str, dict[str, list[int]]] = {"default": {}, "strong": {}}
    same_labels, diffs, sheet = 0, [], []
    load0 = os.getloadavg()
    for i in range(a.scenes):
        got = {}
        for app in (("default", "strong") if i % 2 == 0 else ("strong", "default")):
            cfg = S.SceneConfig(width=w, height=h, appearance=app)
            t0 = time.perf_counter()
            got[app] = S.generate(f"{i:06d}", "train", np.random.default_rng([a.seed, i]), cfg, pb=pb)
            times[app].append(time.perf_counter() - t0)
            for k, (hit, n) in colour_stats(got[app][2]).items():
                c = stats[app].setdefault(k, [0, 0])
                c[0] += hit
                c[1] += n
        (sd, imd, _), (ss, ims, _) = got["default"], got["strong"]
        same_labels += sd == ss and sorted(imd) == sorted(ims) and all(imd[k] == ims[k] for k in imd if k != "rgb.png")
        ra = cv2.imdecode(np.frombuffer(imd["rgb.png"], np.uint8), 1).astype(int)
        rb = cv2.imdecode(np.frombuffer(ims["rgb.png"], np.uint8), 1).astype(int)
        diffs.append(float(np.abs(ra - rb).mean()))
        if i < 4:
            sheet.append((ra.astype(np.uint8), rb.astype(np.uint8)))
    load1 = os.getloadavg()
    print(f"{a.scenes} scenes of seed {a.seed} at {w}x{h}; load average {load0[0]:.1f} before, {load1[0]:.1f} after")
    print("| | default | strong |\n|---|---|---|")
    print(f"| s per scene (median) | {statistics.median(times['default']):.3f} | {statistics.median(times['strong']):.3f} |")
    for k in stats["default"]:
        cells = [f"{stats[m][k][0]}/{stats[m][k][1]} ({100 * stats[m][k][0] / max(1, stats[m][k][1]):.0f}%)" for m in ("default", "strong")]
        print(f"| {k} | {cells[0]} | {cells[1]} |")
    print(f"scenes with identical labels: {same_labels}/{a.scenes}; mean |RGB difference| {statistics.fmean(diffs):.1f} (0-255)")
    if a.sheet and sheet:
        top = np.concatenate([d for d, _ in sheet], 1)
        bottom = np.concatenate([s for _, s in sheet], 1)
        cv2.imwrite(a.sheet, np.concatenate([top, bottom], 0))
        print(f"sheet: {a.sheet} (default above, strong below)")


if __name__ == "__main__":
    main()
