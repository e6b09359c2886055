"""How large the controller's target region is under each map head (iga_jax.bundle.MAP_ACTIVATIONS).

For every task of an evaluation dataset: the bundle's logits, the map under each head, the
connected component the controller targets without detections (iga_jax.deploy.controller.
affordance_component, >= 0.5 of the peak), its area and the share of it inside the task's
ground-truth region. Prints medians (docs/history/2026-12-15-map-head.md).

    python benchmarks/map_head_components.py --bundle demo_out/bundle_aug --data demo_out/eval_scenes
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from iga_jax import bundle as bundle_fmt
from iga_jax.data.dataset import Dataset
from iga_jax.deploy.controller import affordance_component
from iga_jax.deploy.runtime import Perception


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", required=True, help="bundle directory (from iga export)")
    ap.add_argument("--data", required=True, help="evaluation dataset (iga data synth --eval-scenes)")
    ap.add_argument("--tasks", type=int, default=20, help="tasks per scene (the first N)")
    args = ap.parse_args()
    ds, p = Dataset(args.data), Perception(args.bundle)
    e = p.decoder_entry
    stats: dict[str, list[tuple[float, float]]] = {a: [] for a in bundle_fmt.MAP_ACTIVATIONS}
    zero, regions = 0, []
    for sid in ds.scene_ids():
        sc = ds.scene(sid)
        rgb = sc.load_rgb()
        h, w = rgb.shape[:2]
        feats = p.vision_features(p.pixels(rgb))
        for t in sc.tasks[: args.tasks]:
            logits = p.decoder.run([e["output_name"]], {e["input_names"][0]: feats, e["input_names"][1]: p.text_embedding(t.instruction)})[0][0]
            region = sc.load_region(t)
            regions.append(int(region.sum()))
            zero += int(logits.max() <= 0)
            for act in bundle_fmt.MAP_ACTIVATIONS:
                m = cv2.resize(bundle_fmt.affordance_map(logits, act), (w, h), interpolation=cv2.INTER_LINEAR)
                if m.max() <= 0:
                    continue  # the controller refuses: no component
                comp = affordance_component(m)
                stats[act].append((float(comp.sum()), float((comp & region).sum() / comp.sum())))
    print(f"{len(regions)} tasks; relu zero everywhere on {zero}; ground-truth region median {np.median(regions):.0f} px")
    for act, rows in stats.items():
        r = np.asarray(rows)
        print(f"{act:>22}: {len(r)} maps with a component, area median {np.median(r[:, 0]):.0f} px, inside the region median {np.median(r[:, 1]):.2f}")


if __name__ == "__main__":
    main()
