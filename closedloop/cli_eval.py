"""iga eval --run DIR --cache DIR [--split NAME ...] [--report DIR --name NAME]   offline metrics of a run on a feature cache
iga eval sim --bundle B --scenes 1-6 --tasks 20 --methods ... --report DIR   closed loop in simulation (cli.py)

The metrics are train/'s (evaluate.py computes them, offline.py owns offline.json and its "Offline
metrics" section); the command lives here, in the stage after them, because `--report DIR` redraws
the closed-loop report.md (report.py), which only this stage can draw. So every import of it points
to an earlier stage.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from iga_jax.errors import ConfigError, InputError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = "Closed-loop evaluation in simulation: 'iga eval sim --help'."
    p.add_argument("--run", required=True, help="run directory written by 'iga train'")
    p.add_argument("--cache", required=True, help="feature cache to evaluate on (shapes must match the run's config)")
    p.add_argument("--split", action="append", help="split(s) to evaluate (default: every non-empty split); the --report rows cover these")
    p.add_argument("--report", default=None, metavar="DIR",
                   help="report directory (the one 'iga eval sim --report' writes): adds this run's metrics per split and per "
                        "seen/unseen object x instruction group to DIR/offline.json and re-renders DIR/report.md; RUN/eval.json is "
                        "left alone. Without it: RUN/eval.json and JSON on stdout")
    p.add_argument("--name", default=None, help="the run's key in DIR/offline.json and its heading in report.md (default: the run "
                                                 "directory's name); an existing entry of that name is replaced")


def run(args: argparse.Namespace) -> int:
    if args.report is None:
        if args.name is not None:
            raise ConfigError("--name only applies with --report DIR")
        from iga_jax.train.evaluate import eval_run

        result = eval_run(args.run, args.cache, args.split)
        print(json.dumps(result, indent=2))
        return 0
    return _report(args)


def check_report_dir(path: str) -> Path:
    """Refuse a --report that cannot become a writable directory, before any work (nothing is created)."""
    report = Path(path)
    probe = report
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if report.exists() and not report.is_dir():
        raise InputError(f"--report {path}: {report} exists and is not a directory")
    if not probe.is_dir():
        raise InputError(f"--report {path}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"--report {path}: {probe} is not writable")
    return report


def _report(args: argparse.Namespace) -> int:
    report = check_report_dir(args.report)
    name = args.name if args.name is not None else Path(args.run).resolve().name
    if not name.strip() or any(c in name for c in "|\n\r`"):
        raise ConfigError(f"--name: expected a non-empty name without '|', '`' or line breaks, found {name!r}")
    from iga_jax.train.offline import read_offline, write_offline

    read_offline(report)  # a damaged offline.json is refused before the evaluation, not after
    from iga_jax.train.evaluate import (
        offline_eval,  # the training stack (jax) only once the inputs look right
    )

    entry = offline_eval(args.run, args.cache, args.split)
    path = write_offline(report, name, entry)
    # report.md is the closed-loop report's (it may hold `iga eval sim` results too): its renderer
    # redraws it, with the section offline.json now gives.
    from iga_jax.closedloop.report import render

    md = render(report)
    print(f"{'group':<36} {'n':>6} {'KLD':>8} {'SIM':>7} {'NSS':>7} {'top-1':>7} {'sens.':>7}")
    fmt = lambda x: "–" if x is None else f"{x:.3f}"  # noqa: E731
    for row, m in entry["groups"].items():
        print(f"{row:<36} {m['n']:>6} {fmt(m['kld']):>8} {fmt(m['sim']):>7} {fmt(m['nss']):>7} {fmt(m['top1_hit']):>7} "
              f"{fmt(m['instruction_sensitivity'] if m['sensitivity_pairs'] else None):>7}")
    print(f"iga eval: {name} (step {entry['step']}) -> {path}; report: {md}")
    return 0
