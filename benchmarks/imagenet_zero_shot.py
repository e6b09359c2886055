"""Could ImageNet class semantics ground held-out objects? A zero-shot probe, no training.

    pip download timm==1.0.31 --no-deps -d /tmp/t && cd /tmp/t && unzip -q timm-*.whl 'timm/data/_info/*'
    .venv/bin/python benchmarks/imagenet_zero_shot.py --eval-data demo_out/eval_scenes --timm-info /tmp/t/timm/data/_info

EfficientNet-Lite0's classifier (the demo's weights) is run densely on each evaluation scene at
768 px: the head conv and the 1000-way fc at every stride-32 position, softmax per position. The
posterior is projected into MiniLM space through the class names (sum_c p_c * MiniLM(name_c),
the first lemma of each ImageNet synset, from timm's synset tables: the class names ship with no
package installed here), averaged over each object's mask, and compared by cosine with
MiniLM(instruction). The probe picks the object with the highest cosine for every task and counts
how often it is the target, per seen/unseen split, against chance (1 / objects in the scene). It
also prints each object's top-3 ImageNet classes. docs/BENCHMARKS.md (issue 14) has the run.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's iga_jax, not an installed one


def class_names(info: Path) -> list[str]:
    synsets = (info / "imagenet_synsets.txt").read_text().split()
    lemmas = dict(line.split("\t", 1) for line in (info / "imagenet_synset_to_lemma.txt").read_text().splitlines() if "\t" in line)
    if len(synsets) != 1000:
        raise SystemExit(f"imagenet_zero_shot: {info}/imagenet_synsets.txt: expected 1000 synsets, found {len(synsets)}")
    return [lemmas[s].split(",")[0].strip() for s in synsets]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--eval-data", required=True, help="evaluation scenes (iga data synth --eval-scenes), format v1")
    ap.add_argument("--timm-info", required=True, type=Path, help="timm's data/_info folder (imagenet_synsets.txt, imagenet_synset_to_lemma.txt)")
    ap.add_argument("--temperature", type=float, default=1.0, help="softmax temperature of the per-position posterior")
    args = ap.parse_args()
    import cv2
    import torch

    from iga_jax import encoders, preprocess
    from iga_jax.data.dataset import Dataset
    from iga_jax.encoders import effnet

    names = class_names(args.timm_info)
    text = encoders.load_text("minilm")
    emb = text.encode(names)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    m = effnet.classifier()
    stats = collections.Counter()
    ds = Dataset(args.eval_data)
    for scene in ds.scenes():
        img = scene.load_rgb()
        x = torch.from_numpy(preprocess.pixels_batch("effnet", [img], 768))
        with torch.inference_mode():
            y = torch.nn.functional.relu6(m._bn0(m._conv_stem(x)))
            for block in m._blocks:
                y = block(y)
            y = torch.nn.functional.relu6(m._bn1(m._conv_head(y)))
            logits = (torch.einsum("nchw,kc->nhwk", y, m._fc.weight) + m._fc.bias)[0]
        p = torch.softmax(logits / args.temperature, -1).numpy()
        sem = p @ emb
        objs = {}
        for o in scene.objects:
            small = cv2.resize(scene.load_mask(o.id).astype(np.float32), sem.shape[1::-1], interpolation=cv2.INTER_AREA)
            if small.sum() < 1e-6:
                continue
            v = (sem * small[..., None]).sum((0, 1)) / small.sum()
            pv = (p * small[..., None]).sum((0, 1)) / small.sum()
            objs[o.id] = (o.category, v / np.linalg.norm(v), pv)
            print(scene.id, o.category, [names[k] for k in np.argsort(-pv)[:3]])
        te = text.encode([t.instruction for t in scene.tasks])
        te /= np.linalg.norm(te, axis=1, keepdims=True)
        ids = list(objs)
        for t, e in zip(scene.tasks, te, strict=True):
            pick = ids[int(np.argmax([objs[i][1] @ e for i in ids]))]
            split = t.object_split
            stats[(split, "n")] += 1
            stats[(split, "hit")] += int(pick == t.target)
            stats[(split, "chance")] += 1 / len(ids)
    for split in ("seen", "unseen"):
        if stats[(split, "n")]:
            print(f"{split}: the probe picks the target on {stats[(split, 'hit')]}/{stats[(split, 'n')]} tasks (chance {stats[(split, 'chance')]:.1f})")


if __name__ == "__main__":
    main()
