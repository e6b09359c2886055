"""iga data validate | import | synth | show"""

from __future__ import annotations

import argparse
import os
import sys

from iga_jax.errors import IgaError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="{validate,import,synth,show}")
    v = sub.add_parser("validate", help="check a dataset: schema, files, sizes, ids, non-empty maps")
    v.add_argument("dir", help="dataset directory (holds dataset.json)")
    v.add_argument("--quick", action="store_true", help="check that files exist without decoding images")
    i = sub.add_parser("import", help="import hand-labeled images (a folder with labels.csv/json, or LabelMe JSON)")
    i.add_argument("src", help="source folder")
    i.add_argument("--format", required=True, choices=["folder", "labelme"], help="folder: images + masks + labels.csv|json; labelme: polygon JSON labelled <object>/<part> + instructions.json")
    i.add_argument("--out", required=True, help="output dataset directory")
    i.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    s = sub.add_parser("synth", help="generate PyBullet tabletop scenes with part-level labels")
    s.add_argument("--out", required=True, help="output dataset directory (rerun with the same arguments to resume)")
    s.add_argument("--scenes", type=int, default=100, help="number of random scenes (ignored with --eval-scenes)")
    s.add_argument("--seed", type=int, default=0, help="seed: scene i is drawn from (seed, i), whatever the worker count")
    s.add_argument("--workers", type=int, default=None, help="render processes (default: the number of CPU cores)")
    s.add_argument("--size", default="640x480", help="image size WxH")
    s.add_argument("--val", type=float, default=0.1, help="fraction of scenes in the val split (training models and phrasings)")
    s.add_argument("--test", type=float, default=0.1, help="fraction of scenes in the test split (seen and held-out models and phrasings mixed)")
    s.add_argument("--eval-scenes", action="store_true", help="write the six evaluation scenes instead (fixed seeds; 1-3 seen, 4-6 unseen)")
    s.add_argument("--tasks", type=int, default=20, help="tasks per evaluation scene (with --eval-scenes)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    w = sub.add_parser("show", help="write contact sheets: part masks, and each task's instruction over its affordance")
    w.add_argument("dir", help="dataset directory")
    w.add_argument("--out", required=True, help="folder for the PNG sheets (one per scene)")
    w.add_argument("--max-scenes", type=int, default=16, help="sheets for at most this many scenes")
    w.add_argument("--split", choices=["train", "val", "test"], default=None, help="only scenes of this split")


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
        return w, h
    except ValueError:
        raise IgaError(f"--size: expected WxH with both at least 16, e.g. 640x480, found {s!r}") from None


def run(args: argparse.Namespace) -> int:
    from data import dataset

    if args.action == "validate":
        problems = dataset.validate(args.dir, check_images=not args.quick)
        if problems:
            for line in problems[:200]:
                print(line, file=sys.stderr)
            more = " (first 200 shown)" if len(problems) > 200 else ""
            raise dataset.DatasetError(f"{args.dir}: {len(problems)} problem(s){more}")
        info = dataset.Dataset(args.dir).info()
        print(f"ok: {args.dir}: {sum(info['scenes'].values())} scenes {info['scenes']}, {info['objects']} objects, {info['tasks']} tasks")
        return 0
    if args.action == "import":
        from data.importers import IMPORTERS

        res = IMPORTERS[args.format](args.src, args.out, overwrite=args.overwrite)
        print(f"imported {res['scenes']} scenes, {res['tasks']} tasks into {res['path']}")
        for what, msg in res["missing"].items():
            print(f"  missing {what}: {msg}")
        problems = dataset.validate(args.out)
        if problems:
            for line in problems:
                print(line, file=sys.stderr)
            raise dataset.DatasetError(f"{args.out}: the imported dataset has {len(problems)} problem(s)")
        return 0
    if args.action == "synth":
        from data.sim.synth import synthesize

        w, h = _size(args.size)
        workers = args.workers or os.cpu_count() or 1
        res = synthesize(args.out, scenes=args.scenes, seed=args.seed, workers=workers, width=w, height=h, val_frac=args.val,
                         test_frac=args.test, eval_scenes=args.eval_scenes, tasks=args.tasks, overwrite=args.overwrite, progress=True)
        info = dataset.Dataset(args.out).info()
        print(f"wrote {res['written']} scenes ({res['skipped']} already there) to {res['path']}: {info['scenes']}, {info['tasks']} tasks, {res['bytes_written'] / 1e6:.1f} MB written")
        return 0
    from data.show import show

    paths = show(args.dir, args.out, max_scenes=args.max_scenes, split=args.split, progress=True)
    print(f"wrote {len(paths)} contact sheets to {args.out}")
    return 0
