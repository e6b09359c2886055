"""iga data validate | import | synth | show | augment"""

from __future__ import annotations

import argparse
import os
import sys

from iga_jax.errors import IgaError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="{validate,import,synth,show,augment}")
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
    s.add_argument("--eval-seed", type=int, default=None,
                   help="with --eval-scenes: a fresh draw S of six evaluation scenes of the same recipe (same targets and clutter, "
                        "1-3 seen and 4-6 held-out models and phrasings, tasks from the same grammar); without it, the six paper scenes")
    s.add_argument("--appearance", choices=["default", "strong"], default="default",
                   help="default: colours drawn per part, a texture on 30%% of the objects, the table and the light varied (the "
                        "datasets so far). strong: the simulator's restyle: every part its own colour and material (texture, "
                        "shine), so a handle may differ from its body; parts borrowing other objects' colours; distractors "
                        "in the targets' colours; a table picture with mats and cloths; a wider light. Drawn from a generator "
                        "of its own: the scenes' geometry, masks, parts, tasks and maps are the default's, pixel for pixel. "
                        "Not with --eval-scenes (the evaluation scenes keep one look)")
    s.add_argument("--shapes", choices=["fixed", "varied"], default="fixed",
                   help="fixed: every object is one of the model table's two or three parameter sets per category (the "
                        "datasets so far). varied: each training object gets proportions of its own (body radius and "
                        "height, rim, handle size, position and thickness, spout length and angle, ...), drawn from the "
                        "span of its category's training models widened by 15%%, and never within a margin of a held-out "
                        "model; held-out models and the held-out categories (teapot, ladle) stay exactly the table's. "
                        "Drawn from a generator of its own: the categories, colours, camera and light are the fixed "
                        "run's. Not with --eval-scenes (every report measures the same scenes)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    w = sub.add_parser("show", help="write contact sheets: part masks, and each task's instruction over its affordance")
    w.add_argument("dir", help="dataset directory")
    w.add_argument("--out", required=True, help="folder for the PNG sheets (one per scene)")
    w.add_argument("--max-scenes", type=int, default=16, help="sheets for at most this many scenes")
    w.add_argument("--split", choices=["train", "val", "test"], default=None, help="only scenes of this split")
    w.add_argument("--generated", action="store_true", help="only generated (augmented) scenes, each sheet with its before/after pair")
    a = sub.add_parser("augment", help="rotations, restyles and paraphrases of a dataset's train scenes, with provenance (format v1 out)",
                       description="Writes --out: every source scene (val/test unchanged, train with paraphrased tasks <task>-p<m>) "
                                   "and per train scene <id>-r<k> (rotations) and <id>-s<n> (restyles). Rerun the same command to resume.")
    a.add_argument("--in", dest="src", required=True, help="source dataset directory (format v1)")
    a.add_argument("--out", required=True, help="output dataset directory (rerun with the same arguments to resume)")
    a.add_argument("--rotations", type=int, default=0, metavar="K", help="K rotated copies of every train scene (labels warped with the pixels)")
    a.add_argument("--rotation-mode", choices=["object", "image"], default="object", help="object: one labeled object turns about its centre, the vacated background is inpainted; image: the whole image turns (marked 2-D only: no intrinsics)")
    a.add_argument("--max-image-angle", type=float, default=30.0, help="largest |angle| of a whole-image rotation, degrees")
    a.add_argument("--restyle", type=int, default=0, metavar="N", help="N restyled copies of every train scene: everything outside the labeled objects regenerated from a prompt")
    a.add_argument("--inpaint", default="opencv", metavar="BACKEND", help="opencv (offline: cv2.inpaint + procedural textures + colour transfer from the prompt's words) or diffusers:<hub-id-or-local-dir> (any diffusers inpainting pipeline; CUDA when present)")
    a.add_argument("--prompts", default="templates", metavar="SOURCE", help="restyle prompts: templates (offline grammar) or llm:<model> (OpenAI-compatible server at OPENAI_BASE_URL)")
    a.add_argument("--paraphrases", type=int, default=0, metavar="M", help="M paraphrases of every train task (never an instruction of the unseen split)")
    a.add_argument("--llm", default="templates", metavar="SOURCE", help="paraphraser: templates (offline synonyms and frames) or openai:<model> (OPENAI_BASE_URL, OPENAI_API_KEY)")
    a.add_argument("--llm-cache", default=None, help="LLM answer cache folder (default OUT/llm_cache); a rerun with a full cache sends no request")
    a.add_argument("--llm-timeout", type=float, default=60.0, help="seconds per LLM request before the client retries")
    a.add_argument("--llm-retries", type=int, default=4, help="retries per LLM request on timeout, 429 and 5xx (exponential backoff)")
    a.add_argument("--steps", type=int, default=25, help="diffusers: inference steps")
    a.add_argument("--guidance", type=float, default=7.5, help="diffusers: guidance scale")
    a.add_argument("--batch", type=int, default=4, help="diffusers: images per pipeline call")
    a.add_argument("--inpaint-size", type=int, default=None, help="diffusers: longer image side the pipeline works at (default: the image's own)")
    a.add_argument("--seed", type=int, default=0, help="seed: every choice for scene i is drawn from (seed, i, operation, k), whatever the worker count")
    a.add_argument("--workers", type=int, default=None, help="processes (default: the number of CPU cores, or 1 with a diffusers backend; each process loads the backend once)")
    a.add_argument("--overwrite", action="store_true", help="replace an existing output directory")


def _size(s: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
        if w < 16 or h < 16:
            raise ValueError
        return w, h
    except ValueError:
        raise IgaError(f"--size: expected WxH with both at least 16, e.g. 640x480, found {s!r}") from None


def run(args: argparse.Namespace) -> int:
    from iga_jax.data import dataset
    from iga_jax.data.validate import validate

    if args.action == "validate":
        problems = validate(args.dir, check_images=not args.quick)
        if problems:
            for line in problems[:200]:
                print(line, file=sys.stderr)
            more = " (first 200 shown)" if len(problems) > 200 else ""
            raise dataset.DatasetError(f"{args.dir}: {len(problems)} problem(s){more}")
        info = dataset.Dataset(args.dir).info()
        print(f"ok: {args.dir}: {sum(info['scenes'].values())} scenes {info['scenes']}, {info['objects']} objects, {info['tasks']} tasks")
        return 0
    if args.action == "import":
        from iga_jax.data.importers import IMPORTERS

        res = IMPORTERS[args.format](args.src, args.out, overwrite=args.overwrite)
        print(f"imported {res['scenes']} scenes, {res['tasks']} tasks into {res['path']}")
        for what, msg in res["missing"].items():
            print(f"  missing {what}: {msg}")
        problems = validate(args.out)
        if problems:
            for line in problems:
                print(line, file=sys.stderr)
            raise dataset.DatasetError(f"{args.out}: the imported dataset has {len(problems)} problem(s)")
        return 0
    if args.action == "synth":
        from iga_jax.data.sim.synth import synthesize

        w, h = _size(args.size)
        workers = args.workers or os.cpu_count() or 1
        res = synthesize(args.out, scenes=args.scenes, seed=args.seed, workers=workers, width=w, height=h, val_frac=args.val,
                         test_frac=args.test, eval_scenes=args.eval_scenes, tasks=args.tasks, eval_seed=args.eval_seed, overwrite=args.overwrite, progress=True,
                         appearance=args.appearance, shapes=args.shapes)
        info = dataset.Dataset(args.out).info()
        print(f"wrote {res['written']} scenes ({res['skipped']} already there) to {res['path']}: {info['scenes']}, {info['tasks']} tasks, {res['bytes_written'] / 1e6:.1f} MB written")
        return 0
    if args.action == "augment":
        from iga_jax.data.augment import Options, augment

        opts = Options(rotations=args.rotations, rotation_mode=args.rotation_mode, max_image_angle=args.max_image_angle, restyle=args.restyle,
                       inpaint=args.inpaint, prompts=args.prompts, paraphrases=args.paraphrases, llm=args.llm, seed=args.seed,
                       steps=args.steps, guidance=args.guidance, batch=args.batch, size=args.inpaint_size)
        # One process holds a diffusers pipeline (GBs for real weights) and batches; opencv work scales with cores.
        workers = args.workers or (1 if args.inpaint.startswith("diffusers:") and (args.restyle or args.rotations) else os.cpu_count() or 1)
        res = augment(args.src, args.out, opts, workers=workers, llm_cache=args.llm_cache, llm_timeout=args.llm_timeout,
                      llm_retries=args.llm_retries, overwrite=args.overwrite, progress=True)
        problems = validate(args.out)
        if problems:
            for line in problems[:50]:
                print(line, file=sys.stderr)
            raise dataset.DatasetError(f"{args.out}: the augmented dataset has {len(problems)} problem(s)")
        c = res["counts"]
        print(f"wrote {res['path']}: {res['scenes']} scenes {res['splits']}; {c.get('rotations', 0)} rotations, {c.get('restyles', 0)} restyles, {c.get('paraphrases', 0)} paraphrases", flush=True)
        dropped = {k: v for k, v in c.items() if k not in ("rotations", "restyles", "paraphrases") and v}
        if dropped:
            print(f"warning: dropped or skipped: {dropped}", file=sys.stderr)
        llm = res["llm"]
        if llm["requests"] or llm["cache_hits"]:
            print(f"llm: {llm['requests']} requests, {llm['cache_hits']} cache hits, {llm['repairs']} repaired, {llm['invalid']} invalid, {llm['transport_failures']} transport failures")
        return 0
    from iga_jax.data.show import show

    paths = show(args.dir, args.out, max_scenes=args.max_scenes, split=args.split, generated=args.generated, progress=True)
    print(f"wrote {len(paths)} contact sheets to {args.out}")
    return 0
