"""iga eval --run DIR --cache DIR [--split NAME ...]"""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="run directory written by 'iga train'")
    p.add_argument("--cache", required=True, help="feature cache to evaluate on (shapes must match the run's config)")
    p.add_argument("--split", action="append", help="split(s) to evaluate (default: every non-empty split)")


def run(args: argparse.Namespace) -> int:
    from train.evaluate import eval_run

    result = eval_run(args.run, args.cache, args.split)
    print(json.dumps(result, indent=2))
    return 0
