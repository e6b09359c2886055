"""iga train --config NAME --cache DIR --workdir DIR [section.field=value ...] [--resume|--overwrite]"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from iga_jax import config as config_lib
from iga_jax.cli import parse_with_overrides
from iga_jax.errors import DiskFullError, IgaError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help=f"registry name of the config: {', '.join(config_lib.names())}")
    p.add_argument("--cache", required=True, help="feature cache directory (from 'iga cache synth' or 'iga cache build')")
    p.add_argument("--workdir", required=True, help="run directory: config.json, metrics.jsonl, tb/, checkpoints/")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the run in --workdir exactly where its last checkpoint left off")
    g.add_argument("--overwrite", action="store_true", help="delete an existing --workdir and start afresh")
    d = p.add_argument_group("devices and processes (data parallelism; see docs/SCALING.md)")
    d.add_argument("--cpu-devices", type=int, default=None, metavar="N", help="split the CPU into N JAX devices (testing data parallelism on one machine)")
    d.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="jax.distributed coordinator address (process 0's host); enables multi-process training")
    d.add_argument("--num-processes", type=int, default=None, metavar="N", help="total number of training processes")
    d.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's index in [0, N)")
    p.add_argument("--compile-cache", default=os.environ.get("IGA_COMPILE_CACHE", str(Path.home() / ".cache" / "iga-jax" / "xla")),
                   metavar="DIR", help="persistent XLA compilation cache, so reruns skip compiles ('' disables; env IGA_COMPILE_CACHE)")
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
    import jax  # heavy imports only now: jax, flax, orbax, grain

    if args.cpu_devices:
        jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from iga_jax.train import parallel
    from iga_jax.train.trainer import train

    parallel.initialize(args.coordinator, args.num_processes, args.process_id)

    result = train(cfg, args.workdir, args.cache, resume=args.resume, overwrite=args.overwrite)
    if result and jax.process_index() == 0:
        print(json.dumps({"val": result}, indent=2))
    return 0


def error_note(e: IgaError) -> str:
    """On a full disk, what orbax's and tensorboardX's writer threads reported too (folded by train/writers.py)."""
    if not isinstance(e, DiskFullError):
        return ""
    from iga_jax.train import writers

    return writers.disk_full_note()
