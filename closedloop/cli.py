"""iga eval sim --bundle B --scenes 1-6 --tasks 20 --methods iganet,iganet-noaug,box-center-owl,box-center-gt,affordance-gt --report DIR
[--seed S] [--workers W] [--eval-seed S] [--grasp-rule map|paper] [--safety SAFETY.json] [--sensor ideal|d435|ideal,d435]
[--rerun FILE.rrd]"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

from iga_jax.deploy import flags
from iga_jax.errors import ConfigError

DEFAULT_METHODS = "iganet,iganet-noaug,box-center-owl,box-center-gt,affordance-gt"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Closed-loop evaluation: each of the six evaluation scenes is reloaded in PyBullet, rendered, the method "
        "chooses an action through the controller, a floating parallel-jaw gripper executes it and the outcome is "
        "judged (docs/EVAL.md). Writes DIR/results.json, DIR/report.md, DIR/success.png and DIR/strips/. "
        "Success thresholds are overrides: criteria.grasp_lift_m=0.05 (see closedloop/execute.py Criteria)."
    )
    p.add_argument("--bundle", default=None, help="bundle directory (from 'iga export') for the method iganet")
    p.add_argument("--bundle-noaug", default=None, help="bundle trained with the same budget on the unaugmented set, for iganet-noaug")
    p.add_argument("--owl", default=None,
                   help="OWL-ViT detector for box-center-owl: a transformers save_pretrained directory or Hub id with its processor "
                        "(default: the bundle's own vision encoder from its model_card.json, when it is an OWL-ViT, else the random-weight owlvit-random:demo; "
                        "offline these are random weights, labelled so in the report)")
    p.add_argument("--owl-threshold", type=float, default=0.1,
                   help="box-center-owl score threshold; the best box is used even below it, and each task records whether it passed")
    p.add_argument("--scenes", default="1-6", help="evaluation scenes: a range '1-6' or a list '1,4'")
    p.add_argument("--tasks", type=int, default=20, help="tasks per scene (the first N of the scene's task list)")
    p.add_argument("--methods", default=DEFAULT_METHODS, help=f"comma-separated methods (default: {DEFAULT_METHODS})")
    p.add_argument("--report", required=True, help="output directory: results.json, report.md, success.png, strips/")
    p.add_argument("--seed", type=int, default=0,
                   help="chooses which successes and failures report.md's image strips show, and is recorded with every task; "
                        "it changes neither the scenes nor the tasks (for other scenes use --eval-seed)")
    p.add_argument("--eval-seed", type=int, default=None,
                   help="evaluate on fresh draw S of six evaluation scenes of the same recipe (same targets and clutter, 1-3 seen and "
                        "4-6 held-out models and phrasings, tasks from the same grammar); default: the six paper scenes. With "
                        "--eval-data, the dataset must be 'iga data synth --eval-scenes --eval-seed S'")
    flags.add_grasp_rule(p, default=None, note="; the same for every method")
    p.add_argument("--safety", default=None,
                   help="safety JSON whose `gripper` section (iga_jax/gripper.py) the controller plans for and the simulated gripper "
                        "is built from (default: the 85 mm stroke gripper)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (each runs whole (method, scene) jobs)")
    p.add_argument("--eval-data", default=None, help="dataset from 'iga data synth --eval-scenes' to read the scenes from (default: generate them in memory)")
    p.add_argument("--size", default="640x480", help="render size WxH when the scenes are generated in memory")
    p.add_argument("--strip-samples", type=int, default=2, help="successes and failures shown per scene in report.md")
    p.add_argument("--overwrite", action="store_true", help="discard finished jobs in DIR/jobs instead of resuming from them "
                   "(without it a finished job is resumed only when its tasks, seeds, criteria, bundle, sensor, executor and package version all match)")
    p.add_argument("--sensor", default="ideal",
                   help="what the controller sees: 'ideal' (the simulator's exact depth and calibration), 'd435' (an Intel RealSense "
                        "D435 model: depth noise growing with distance, holes at edges and on dark or shiny surfaces, 1 mm "
                        "quantisation, a hand-eye calibration error per scene; docs/EVAL.md \"Sensing\"), or both, 'ideal,d435', "
                        "reported side by side. The judge always measures the true scene")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="write one 3-D recording of every task run for the Rerun viewer: the RGB, the depth as points in the base frame, "
                        "the map, the grasp's jaws or the push path, the executed motion, the objects before and after, and the verdict, "
                        "on a `task` and a `sim_time` timeline. Tasks of jobs resumed from DIR/jobs are not in it (--overwrite records "
                        "them). Needs rerun-sdk: pip install 'iga-jax[viz]' (docs/EVAL.md 'Recordings')")


def parse_scenes(s: str) -> list[int]:
    out: list[int] = []
    try:
        for part in s.split(","):
            if "-" in part:
                a, b = (int(x) for x in part.split("-"))
                out += list(range(a, b + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise ConfigError(f"--scenes: expected a range like 1-6 or a list like 1,4, found {s!r}") from None
    bad = [k for k in out if not 1 <= k <= 6]
    if bad or not out:
        raise ConfigError(f"--scenes: the evaluation scenes are 1-6, found {s!r}")
    return sorted(set(out))


def parse_sensors(s: str) -> list[str]:
    """--sensor: one condition or a comma list of them (each a full run of every method)."""
    from iga_jax.closedloop.sensor import get_sensor

    names = [x.strip() for x in s.split(",") if x.strip()]
    if not names or len(set(names)) != len(names):
        raise ConfigError(f"--sensor: expected one or more distinct names like 'ideal' or 'ideal,d435', found {s!r}")
    for n in names:
        get_sensor(n)  # one line naming the choices when unknown
    return names


def criteria_from(overrides: list[str]) -> dict:
    from iga_jax.closedloop.execute import Criteria
    from iga_jax.config import override_sections

    return dataclasses.asdict(override_sections({"criteria": Criteria()}, overrides)["criteria"])


def owl_options(args: argparse.Namespace) -> dict:
    """box-center-owl's detector, resolved and loaded once here so a bad one fails before any work
    (the workers then load the same checkpoint); what results.json records about it."""
    from iga_jax.closedloop import owl

    if not 0.0 <= args.owl_threshold <= 1.0:
        raise ConfigError(f"--owl-threshold: expected a score in [0, 1], found {args.owl_threshold}")
    src = owl.resolve_source(args.owl, args.bundle, args.bundle_noaug)
    owl.ensure_processor(src)
    owl.OwlDetector.load(src.model, threshold=args.owl_threshold).check()
    return {"owl": src.model, "owl_threshold": args.owl_threshold, "owl_origin": src.origin, "owl_random_weights": src.random_weights}


def parse(p: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """Flags, and `criteria.<field>=value` overrides (iga_jax.config.override_sections)."""
    from iga_jax.cli import parse_with_overrides

    return parse_with_overrides(p, argv)


def run(args: argparse.Namespace) -> int:
    import shutil

    from iga_jax.closedloop.methods import METHODS
    from iga_jax.closedloop.report import write_report
    from iga_jax.closedloop.run import EvalSpec, evaluate

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ConfigError(f"--methods: unknown {', '.join(unknown) or 'empty list'} (expected some of {', '.join(METHODS)})")
    if args.tasks < 1:
        raise ConfigError(f"--tasks: expected >= 1, found {args.tasks}")
    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--size: expected WxH like 640x480, found {args.size!r}") from None
    from iga_jax.deploy.controller import DEFAULT_GRASP_RULE
    from iga_jax.deploy.safety import load_safety

    kw = {"bundle": args.bundle, "bundle_noaug": args.bundle_noaug, "owl": args.owl, "grasp_rule": args.grasp_rule or DEFAULT_GRASP_RULE,
          "gripper": load_safety(args.safety).gripper.to_dict()}
    # Fail before any work when a method lacks its input (the checks are in make_method).
    for m in methods:
        if m in ("iganet", "iganet-noaug") and not kw["bundle" if m == "iganet" else "bundle_noaug"]:
            raise ConfigError(f"method {m} needs {'--bundle' if m == 'iganet' else '--bundle-noaug'}")
    for b in (args.bundle, args.bundle_noaug):
        if b and not Path(b, "model_card.json").is_file():
            raise ConfigError(f"bundle {b}: no model_card.json (write a bundle with 'iga export')")
    if "box-center-owl" in methods:
        kw.update(owl_options(args))
    if args.rerun:
        from iga_jax.deploy.recording import check_path, import_rerun

        check_path(args.rerun)
        import_rerun()  # a missing extra fails before any work
    report = Path(args.report)
    if args.overwrite and (report / "jobs").exists():
        shutil.rmtree(report / "jobs")
    spec = EvalSpec(methods, parse_scenes(args.scenes), args.tasks, args.seed, max(1, args.workers), report, {**kw, "threads": 1},
                    criteria_from(args.overrides), args.eval_data, (w, h), args.eval_seed, parse_sensors(args.sensor), args.rerun)
    res = evaluate(spec)
    out = write_report(res, report, per=args.strip_samples)
    from iga_jax.closedloop.report import tally

    for sensor in spec.sensors:
        t = tally([r for r in res["results"] if r.get("sensor", "ideal") == sensor])
        for m in methods:
            k = sum(t[(m, s)][0] for s in spec.scenes)
            n = sum(t[(m, s)][1] for s in spec.scenes)
            print(f"{m:<16} {sensor:<6} {k}/{n} ({100 * k / max(n, 1):.0f}%)")
    resumed = res.get("resumed_tasks", 0)
    ran = f"{len(res['results']) - resumed} tasks run in {res['wall_s']:.0f} s ({res['tasks_per_s']} tasks/s)" if res["tasks_per_s"] else "no task run"
    print(f"iga eval sim: {ran}, {resumed} resumed from {report / 'jobs'}; report: {out}")
    if args.rerun:
        note = f"; the {resumed} resumed tasks are not in it (--overwrite reruns and records them)" if resumed else ""
        print(f"iga eval sim: recording {args.rerun} ({len(res['results']) - resumed} tasks{note})")
    return 0
