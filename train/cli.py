"""iga train --config NAME --cache DIR --workdir DIR [section.field=value ...] [--resume|--overwrite]"""

from __future__ import annotations

import argparse
import json

from iga_jax import config as config_lib
from iga_jax.cli import parse_with_overrides


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help=f"registry name of the config: {', '.join(config_lib.names())}")
    p.add_argument("--cache", required=True, help="feature cache directory (from 'iga cache synth' or 'iga cache build')")
    p.add_argument("--workdir", required=True, help="run directory: config.json, metrics.jsonl, tb/, checkpoints/")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the run in --workdir exactly where its last checkpoint left off")
    g.add_argument("--overwrite", action="store_true", help="delete an existing --workdir and start afresh")
    p.usage = "iga train --config NAME --cache DIR --workdir DIR [--resume | --overwrite] [section.field=value ...]"
    p.epilog = (
        "Overrides: section.field=value (or --section.field=value), anywhere on the line.\n"
        "Config fields (values shown are the b32 defaults; every field can be overridden):\n"
        + config_lib.describe(config_lib.get_config("b32"))
    )


def parse(p: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    return parse_with_overrides(p, argv)


def run(args: argparse.Namespace) -> int:
    cfg = config_lib.get_config(args.config, args.overrides)
    from train.trainer import train  # heavy: jax, flax, orbax, grain

    result = train(cfg, args.workdir, args.cache, resume=args.resume, overwrite=args.overwrite)
    if result:
        print(json.dumps({"val": result}, indent=2))
    return 0
