"""iga eval --run DIR --cache DIR [--split NAME ...]   offline metrics of a run on a feature cache
iga eval sim --bundle B --scenes 1-6 --tasks 20 --methods ... --report DIR   closed loop in simulation"""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = "Closed-loop evaluation in simulation: 'iga eval sim --help'."
    p.add_argument("--run", required=True, help="run directory written by 'iga train'")
    p.add_argument("--cache", required=True, help="feature cache to evaluate on (shapes must match the run's config)")
    p.add_argument("--split", action="append", help="split(s) to evaluate (default: every non-empty split)")


def parse(p: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """`iga eval sim ...` is the closed loop (closedloop/cli.py); anything else is the offline evaluation."""
    if argv and argv[0] == "sim":
        from closedloop import cli as sim_cli
        from iga_jax.cli import parse_with_overrides

        sp = argparse.ArgumentParser(prog="iga eval sim", formatter_class=argparse.RawDescriptionHelpFormatter)
        sim_cli.add_arguments(sp)
        args = parse_with_overrides(sp, argv[1:])
        args.action = "sim"
        return args
    args = p.parse_args(argv)
    args.action = None
    return args


def run(args: argparse.Namespace) -> int:
    if args.action == "sim":
        from closedloop import cli as sim_cli

        return sim_cli.run(args)
    from train.evaluate import eval_run

    result = eval_run(args.run, args.cache, args.split)
    print(json.dumps(result, indent=2))
    return 0
