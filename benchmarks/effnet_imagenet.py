"""ImageNet plausibility of the EfficientNet-Lite0 weights as this project loads them, on rendered objects.

    python benchmarks/effnet_imagenet.py [--views 6] [--size 224] [--spec effnet-lite2]

Renders pybullet_data objects whose ImageNet class is unambiguous (soccer ball, teddy bear, mug,
bicycle, race car, table) from several viewpoints with TinyRenderer, and counts how often an
expected class is top-1 / top-5 of the classifier on the same weights (iga_jax.encoders.effnet.
classifier), for three inputs: ours ((x - 127) / 128 with symmetric k//2 padding), ImageNet
mean/std normalisation, and random initialisation. A wrong normalisation or a mis-wired layer
shows up here long before it shows up in the decoder's metrics. docs/QUALITY.md records it.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's iga_jax, not an installed one

# pybullet_data file -> (label, ImageNet class indices that count as right).
OBJECTS = {
    "soccerball.urdf": ("soccer ball", {805}),
    "teddy_large.urdf": ("teddy bear", {850}),
    "objects/mug.urdf": ("mug", {504, 968}),  # coffee mug, cup
    "bicycle/bike.urdf": ("bicycle", {444, 671, 870}),  # bicycle-built-for-two, mountain bike, tricycle
    "racecar/racecar.urdf": ("race car", {751, 817, 511}),  # racer, sports car, convertible
    "table/table.urdf": ("table", {532, 526}),  # dining table, desk
}


def render(p, urdf: str, views: int, size: int) -> list[np.ndarray]:
    import pybullet_data

    p.resetSimulation()
    body = p.loadURDF(str(Path(pybullet_data.getDataPath()) / urdf), useFixedBase=True)
    lo, hi = (np.array(v) for v in p.getAABB(body))
    for j in range(p.getNumJoints(body)):
        a, b = (np.array(v) for v in p.getAABB(body, j))
        lo, hi = np.minimum(lo, a), np.maximum(hi, b)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    out = []
    for k in range(views):
        yaw = 360.0 * k / views + 20
        view = p.computeViewMatrixFromYawPitchRoll(centre.tolist(), radius * 2.2, yaw, -25, 0, 2)
        proj = p.computeProjectionMatrixFOV(50, 1.0, 0.01, 100)
        _, _, rgba, _, _ = p.getCameraImage(size, size, view, proj, renderer=p.ER_TINY_RENDERER,
                                            lightDirection=[1, 1, 2], lightAmbientCoeff=0.6, lightDiffuseCoeff=0.5,
                                            lightSpecularCoeff=0.1, shadow=0, lightDistance=10, lightColor=[1, 1, 1])
        out.append(np.asarray(rgba, np.uint8).reshape(size, size, 4)[..., :3].copy())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=6, help="viewpoints per object (yaw around it)")
    ap.add_argument("--size", type=int, default=224, help="render and classifier input size in px")
    ap.add_argument("--spec", default="effnet-lite0", help="vision encoder spec whose weights to classify with (effnet-lite0, effnet-lite2, or KIND:/path/weights)")
    ap.add_argument("--save", default=None, help="write the renders as a contact sheet PNG here")
    args = ap.parse_args()
    import pybullet
    import torch
    from pybullet_utils import bullet_client

    from iga_jax import preprocess
    from iga_jax.encoders import effnet

    p = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
    images, labels = [], []
    for urdf, (label, want) in OBJECTS.items():
        for im in render(p, urdf, args.views, args.size):
            images.append(im)
            labels.append((label, want))
    ours = torch.from_numpy(preprocess.pixels_batch("effnet", images, args.size))
    resized = np.stack([preprocess.resize_cv2(im, args.size, args.size) for im in images]).astype(np.float32) / 255
    mean, std = np.array([0.485, 0.456, 0.406], np.float32), np.array([0.229, 0.224, 0.225], np.float32)
    imagenet = torch.from_numpy(((resized - mean) / std).transpose(0, 3, 1, 2).copy())
    kind, _, target = args.spec.partition(":")
    trained = effnet.classifier(args.spec, target)
    torch.manual_seed(0)
    random = effnet.build_module(classify=True, variant=effnet.variant_of(kind).name).eval()
    rows = [("ours: (x-127)/128, symmetric k//2 padding", trained, ours), ("ImageNet mean/std", trained, imagenet),
            ("random init", random, ours)]
    print(f"{len(images)} renders ({len(OBJECTS)} objects x {args.views} views, {args.size} px, TinyRenderer)")
    print("| input | top-1 | top-5 | per object (top-1 of views) |")
    print("|---|---|---|---|")
    for name, model, x in rows:
        with torch.no_grad():
            logits = model(x).numpy()
        top5 = np.argsort(-logits, 1)[:, :5]
        t1 = [int(t[0]) in w for t, (_, w) in zip(top5, labels, strict=True)]
        t5 = [bool(set(t.tolist()) & w) for t, (_, w) in zip(top5, labels, strict=True)]
        per = {}
        for ok, (label, _) in zip(t1, labels, strict=True):
            per.setdefault(label, []).append(ok)
        detail = ", ".join(f"{k} {sum(v)}/{len(v)}" for k, v in per.items())
        print(f"| {name} | {np.mean(t1):.2f} | {np.mean(t5):.2f} | {detail} |")
    if args.save:
        import cv2

        n = args.views
        rows_img = [np.concatenate(images[i : i + n], 1) for i in range(0, len(images), n)]
        cv2.imwrite(args.save, cv2.cvtColor(np.concatenate(rows_img, 0), cv2.COLOR_RGB2BGR))
        print(f"renders: {args.save} ({math.ceil(len(images) / n)} rows)")


if __name__ == "__main__":
    main()
