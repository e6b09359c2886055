"""With vs without augmentation, same training budget, metrics on held-out (unseen) scenes.

    .venv/bin/python benchmarks/augment_ablation.py [--scenes 40] [--size 320x240] [--steps 300] [--out /tmp/iga-ablation]

1. `iga data synth` train scenes (seen models and phrasings only) and the six evaluation scenes;
   scenes 4-6 (held-out models and held-out phrasings) form the unseen evaluation set.
2. `iga data augment` of the train scenes (rotations, opencv restyles, template paraphrases).
3. `iga cache build --config tiny` of all three (random-weight OWL-ViT tiny + the real MiniLM).
4. `iga train --config tiny` on the plain and on the augmented cache with the same steps and
   batch size, then `iga eval` of both on the unseen cache.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path


def iga(*args: str) -> None:
    t0 = time.time()
    r = subprocess.run([sys.executable, "-m", "iga_jax.cli", *args], capture_output=True, text=True)
    print(f"[{time.time() - t0:6.1f} s] iga {' '.join(args)}", flush=True)
    if r.returncode:
        print(r.stdout[-2000:], r.stderr[-4000:])
        raise SystemExit(r.returncode)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--out", default="/tmp/iga-ablation")
    ap.add_argument("--augment", default="--rotations 2 --restyle 2 --paraphrases 2")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    over = ["model.text_dim=384", f"train.steps={args.steps}", "train.eval_every=0", f"train.ckpt_every={args.steps}"]
    if not (out / "train" / "dataset.json").exists():
        iga("data", "synth", "--out", str(out / "train"), "--scenes", str(args.scenes), "--size", args.size, "--val", "0", "--test", "0", "--seed", "0")
    if not (out / "eval" / "dataset.json").exists():
        iga("data", "synth", "--eval-scenes", "--out", str(out / "eval"), "--size", args.size, "--tasks", "20")
        meta = json.loads((out / "eval" / "dataset.json").read_text())
        meta["splits"] = {"test": [s for s in meta["splits"]["test"] if s in ("eval-4", "eval-5", "eval-6")]}
        (out / "eval" / "dataset.json").write_text(json.dumps(meta))
    if not (out / "aug" / "dataset.json").exists():
        iga("data", "augment", "--in", str(out / "train"), "--out", str(out / "aug"), *args.augment.split(), "--seed", "0")
    for name in ("train", "aug", "eval"):
        if not (out / f"cache-{name}" / "manifest.json").exists():
            iga("cache", "build", "--config", "tiny", "--data", str(out / name), "--out", str(out / f"cache-{name}"), "model.text_dim=384")
    res = {}
    for name in ("train", "aug"):
        run = out / f"run-{name}"
        shutil.rmtree(run, ignore_errors=True)
        iga("train", "--config", "tiny", "--cache", str(out / f"cache-{name}"), "--workdir", str(run), *over)
        iga("eval", "--run", str(run), "--cache", str(out / "cache-eval"))
        res[name] = json.loads((run / "eval.json").read_text())
    print(json.dumps({"steps": args.steps, "scenes": args.scenes, "augment": args.augment, "unseen_eval": res}, indent=1))


if __name__ == "__main__":
    main()
