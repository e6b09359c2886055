"""`iga data synth`: many scenes in parallel processes, written as a format-v1 dataset.

Scene i is drawn from `np.random.default_rng([seed, i])` in a freshly reset simulation, so the
output is byte-identical whatever the worker count or order. Each scene folder is written
atomically and dataset.json last; a rerun with the same arguments skips finished scenes
(resume after a kill), and one with other arguments is refused.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from iga_jax import io
from iga_jax.data.dataset import DatasetError, claim_output, scene_complete, write_dataset_json, write_scene
from iga_jax.data.sim import objects
from iga_jax.data.sim import scene as scene_lib

# The six evaluation scenes mirror the paper's: 1-3 seen objects and instructions, 4-6 unseen.
# Fixed seeds, independent of --seed, so every user evaluates on the same six scenes.
EVAL_SEEDS = {1: 910001, 2: 910002, 3: 910003, 4: 910004, 5: 910005, 6: 910006}
EVAL_TARGETS = (5, 6)
# Fresh draws (`--eval-seed S`): six new scenes of the same recipe (same targets per scene, same
# clutter, scenes 1-3 seen models and phrasings, 4-6 held-out ones, tasks from the same grammar),
# scene k drawn from default_rng([EVAL_DRAW_KEY, S, k]): a stream no paper scene or training
# scene (default_rng([seed, i])) uses.
EVAL_DRAW_KEY = 7_310_013


def eval_rng(k: int, eval_seed: int | None) -> np.random.Generator:
    """The generator of evaluation scene k: the paper scene's fixed seed, or draw `eval_seed`'s."""
    return np.random.default_rng(EVAL_SEEDS[k] if eval_seed is None else [EVAL_DRAW_KEY, int(eval_seed), k])


def plan(n: int, val_frac: float, test_frac: float) -> list[str]:
    """Split of each scene index: the last scenes go to test, those before them to val."""
    n_test = int(round(n * test_frac))
    n_val = int(round(n * val_frac))
    return ["train"] * (n - n_val - n_test) + ["val"] * n_val + ["test"] * n_test


def _job(args: tuple) -> tuple[str, str, int]:
    out, seed, index, split, cfg_dict = args
    sid = f"{index:06d}"
    scenes_dir = Path(out) / "scenes"
    if scene_complete(scenes_dir, sid):
        return sid, split, -1
    cfg = scene_lib.SceneConfig(**cfg_dict)
    held_out = split == "test"
    # Train and val: training models and phrasings only. Test: everything mixed, so all four
    # (object, instruction) x (seen, unseen) combinations occur.
    sc, images, spec = scene_lib.generate(
        sid, split, np.random.default_rng([seed, index]), cfg,
        unseen_objects=None if held_out else False, unseen_instructions=None if held_out else False, pb=_client(),
    )
    sc["source"] = {"generator": "iga data synth", "seed": seed, "index": index}
    if cfg.appearance != "default":
        sc["source"]["appearance"] = cfg.appearance
    if cfg.shapes != "fixed":
        sc["source"]["shapes"] = cfg.shapes
    write_scene(scenes_dir, sc, images, {"sim.json": spec})
    return sid, split, sum(len(v) for v in images.values())


_PB = None


def _client():
    """One pybullet client per worker process, reset before every scene."""
    global _PB
    if _PB is None:
        _PB = scene_lib.connect()
    return _PB


def eval_scene(k: int, tasks: int = 20, width: int = 640, height: int = 480, pb=None, eval_seed: int | None = None,
               grasp_stroke_m: float | None = None) -> tuple[dict, dict[str, bytes], dict]:
    """Evaluation scene k (1-6) in memory: (scene.json dict, {file: PNG bytes}, sim spec).

    eval_seed None: the paper's six scenes (fixed seeds). An int: scene k of that fresh draw.
    grasp_stroke_m: the stroke grasp tasks are checked against (scene.part_fits_stroke); None:
    the default gripper's.
    """
    if k not in EVAL_SEEDS:
        raise DatasetError(f"evaluation scene: expected 1-6, found {k}")
    cfg = dataclasses.replace(scene_lib.SceneConfig(width=width, height=height), targets=EVAL_TARGETS)
    if grasp_stroke_m is not None:
        cfg = dataclasses.replace(cfg, grasp_stroke_m=float(grasp_stroke_m))
    unseen = k >= 4
    sc, images, spec = scene_lib.generate(f"eval-{k}", "test", eval_rng(k, eval_seed), cfg, unseen_objects=unseen, unseen_instructions=unseen, n_tasks=tasks, pb=pb)
    sc["source"] = {"generator": "iga data synth --eval-scenes", "eval_scene": k, "seed": EVAL_SEEDS[k] if eval_seed is None else [EVAL_DRAW_KEY, int(eval_seed), k],
                    "seen": not unseen, "eval_seed": eval_seed}
    return sc, images, spec


def draw_name(eval_seed: int | None) -> str:
    """How reports name a draw of the evaluation scenes."""
    return "the six paper scenes (fixed seeds)" if eval_seed is None else f"fresh draw --eval-seed {eval_seed}"


def _eval_job(args: tuple) -> tuple[str, str, int]:
    out, k, n_tasks, cfg_dict, eval_seed = args
    sid = f"eval-{k}"
    scenes_dir = Path(out) / "scenes"
    if scene_complete(scenes_dir, sid):
        return sid, "test", -1
    sc, images, spec = eval_scene(k, n_tasks, cfg_dict["width"], cfg_dict["height"], pb=_client(), eval_seed=eval_seed)
    write_scene(scenes_dir, sc, images, {"sim.json": spec})
    return sid, "test", sum(len(v) for v in images.values())


def synthesize(out: str | os.PathLike, *, scenes: int, seed: int = 0, workers: int = 1, width: int = 640, height: int = 480,
               val_frac: float = 0.1, test_frac: float = 0.1, eval_scenes: bool = False, tasks: int = 20,
               eval_seed: int | None = None, overwrite: bool = False, progress: bool = False, appearance: str = "default",
               shapes: str = "fixed") -> dict:
    """Write a dataset of `scenes` random scenes (or the six evaluation scenes, or a fresh draw of
    them with `eval_seed`). Returns a summary. appearance, shapes: scene_lib.SceneConfig's."""
    out = Path(out)
    if appearance not in scene_lib.APPEARANCES:
        raise DatasetError(f"--appearance: expected one of {', '.join(scene_lib.APPEARANCES)}, found {appearance!r}")
    if appearance != "default" and eval_scenes:
        raise DatasetError("--appearance: the evaluation scenes keep the default appearance (every report measures the same scenes)")
    if shapes not in objects.SHAPES:
        raise DatasetError(f"--shapes: expected one of {', '.join(objects.SHAPES)}, found {shapes!r}")
    if shapes != "fixed" and eval_scenes:
        raise DatasetError("--shapes: the evaluation scenes keep the model table's shapes (every report measures the same scenes)")
    cfg = dataclasses.asdict(scene_lib.SceneConfig(width=width, height=height, appearance=appearance, shapes=shapes))
    if eval_seed is not None and not eval_scenes:
        raise DatasetError("--eval-seed draws evaluation scenes: give it with --eval-scenes")
    if eval_scenes:
        args = {"eval_scenes": True, "tasks": tasks, "width": width, "height": height}
        if eval_seed is not None:  # absent for the paper scenes: their synth.json stays as it was
            args["eval_seed"] = int(eval_seed)
        jobs = [(str(out), k, tasks, cfg, eval_seed) for k in range(1, 7)]
        fn = _eval_job
    else:
        if scenes < 1:
            raise DatasetError(f"--scenes: expected at least 1, found {scenes}")
        args = {"scenes": scenes, "seed": seed, "width": width, "height": height, "val_frac": val_frac, "test_frac": test_frac}
        if appearance != "default":  # absent by default: synth.json of the datasets so far stays as it was (resume)
            args["appearance"] = appearance
        if shapes != "fixed":  # likewise absent by default
            args["shapes"] = shapes
        jobs = [(str(out), seed, i, split, cfg) for i, split in enumerate(plan(scenes, val_frac, test_frac))]
        fn = _job
    claim_output(out, args, overwrite, "iga data synth", "synth.json")
    io.sweep_stale(out / "scenes")  # half-written scenes of a killed run
    from iga_jax.progress import run_jobs

    # chunks keep the ordered map cheap
    results = run_jobs(fn, jobs, workers=workers, desc="scenes", unit="scene", progress=progress,
                       chunksize=max(1, min(8, len(jobs) // (4 * max(workers, 1)))))
    splits: dict[str, list[str]] = {}
    for sid, split, _ in results:
        splits.setdefault(split, []).append(sid)
    name = ("iga-synth-eval" if eval_seed is None else f"iga-synth-eval-draw{eval_seed}") if eval_scenes else f"iga-synth-seed{seed}"
    write_dataset_json(out, splits, name=name, created_by="iga data synth", generator={"name": "iga data synth (pybullet TinyRenderer)", **args})
    written = [b for _, _, b in results if b >= 0]
    return {"path": str(out), "scenes": len(results), "written": len(written), "skipped": len(results) - len(written), "bytes_written": int(sum(written))}
