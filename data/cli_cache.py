"""iga cache synth | verify | info"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from iga_jax import config as config_lib
from iga_jax.cli import parse_with_overrides
from iga_jax.errors import CacheError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="{synth,verify,info}")
    s = sub.add_parser("synth", help="write a synthetic cache in a config's shapes (tests, demo)")
    s.add_argument("--config", required=True, help=f"config whose model shapes to use: {', '.join(config_lib.names())}")
    s.add_argument("--out", required=True, help="output cache directory (must not exist, unless --overwrite)")
    s.add_argument("--seed", type=int, default=None, help="generator seed (default: data.synth_seed)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output directory")
    s.epilog = "Config overrides (section.field=value, e.g. data.synth_train=256) may follow."
    v = sub.add_parser("verify", help="re-hash every shard and check every shape")
    v.add_argument("dir", help="feature cache directory")
    i = sub.add_parser("info", help="print fingerprints, counts, splits and bytes per sample")
    i.add_argument("dir", help="feature cache directory")
    i.add_argument("--json", action="store_true", help="print machine-readable JSON")


def parse(p: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    return parse_with_overrides(p, argv)


def run(args: argparse.Namespace) -> int:
    from iga_jax.features import FeatureCache

    if args.action == "synth":
        cfg = config_lib.get_config(args.config, args.overrides)
        out = Path(args.out)
        if out.exists() and any(out.iterdir()):
            if not args.overwrite:
                raise CacheError(f"{out} exists; pass --overwrite to replace it")
            shutil.rmtree(out)
        from data.synth_cache import build_synthetic_cache

        build_synthetic_cache(cfg, out, seed=args.seed, progress=True)
        info = FeatureCache(out).info()
        print(f"wrote {info['samples']} samples {info['splits']} to {out} ({info['bytes'] / 1e6:.1f} MB)")
        return 0
    cache = FeatureCache(args.dir)
    if args.action == "verify":
        r = cache.verify(progress=True)
        print(f"ok: {args.dir}: {r['samples']} samples in {r['shards']} shards, {r['files']} files, {r['bytes'] / 1e6:.1f} MB verified")
        return 0
    info = cache.info()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['path']}  ({info['format']})")
    print(f"  samples: {info['samples']}  splits: {info['splits']}  shards: {info['shards']}  instructions: {info['instructions']}")
    print(f"  shapes: vision {info['shapes']['vision']}  text {info['shapes']['text']}  map {info['shapes']['map']}")
    print(f"  bytes: {info['bytes'] / 1e6:.1f} MB  ({info['bytes_per_sample'] / 1e3:.1f} kB per sample)")
    for role, fp in info["encoders"].items():
        print(f"  {role} encoder: {fp.get('name')}  weights {fp.get('weights_id')}  out {fp.get('output_shape')} {fp.get('output_dtype')}")
    return 0
