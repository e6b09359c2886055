"""iga cache build | merge | migrate | synth | verify | info"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from iga_jax import config as config_lib
from iga_jax.cli import parse_with_overrides
from iga_jax.errors import CacheError


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="{build,merge,migrate,synth,verify,info}")
    b = sub.add_parser("build", help="run the frozen encoders over a dataset into a cache (resumable, shardable)",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("--data", required=True, help="dataset in format v1 (a directory with dataset.json, docs/DATA.md), or a directory "
                   "with records.jsonl / the .jsonl file itself (the older flat form, see data/cache_build.py)")
    b.add_argument("--out", required=True, help="cache directory; an existing one with equal fingerprints is resumed/extended")
    b.add_argument("--config", default="demo", help=f"config giving the map size and the default encoders: {', '.join(config_lib.names())} (default: demo)")
    b.add_argument("--vision", default=None, help="vision encoder spec, e.g. effnet-lite0 (offline, ImageNet), effnet-lite0-s32, effnet-lite2, effnet-lite0-s16 (48x48: with model.upsample=1,2,1,1), owlvit:google/owlvit-base-patch32, owlvit:DIR, owlvit-random:demo (default: the config's encoders.vision)")
    b.add_argument("--text", default=None, help="text encoder spec, e.g. use:https://tfhub.dev/google/universal-sentence-encoder/4, use:DIR, minilm (default: the config's encoders.text)")
    b.add_argument("--batch", type=int, default=None, help="images per vision forward pass (default: the config's encoders.batch)")
    b.add_argument("--shard", default=None, metavar="i/n", help="build only part i of n (by image id); join the parts with 'iga cache merge'")
    b.add_argument("--image-size", type=int, default=None, help="vision input size in px, as for `iga export` (default: encoders.image_size; 0 = the checkpoint's own)")
    b.add_argument("--threads", type=int, default=None, help="torch/TF CPU threads (default: encoders.threads)")
    b.epilog = ("Config overrides (section.field=value, e.g. data.shard_size=128) may follow.\n"
                "Rerunning the same command after an interruption skips every committed sample.")
    mg = sub.add_parser("merge", help="join caches with equal fingerprints (e.g. the --shard i/n parts) into a new one")
    mg.add_argument("--out", required=True, help="the merged cache directory (must not exist)")
    mg.add_argument("parts", nargs="+", help="input cache directories")
    mg.add_argument("--shard-size", type=int, default=None, help="samples per shard of the merged cache (default: the inputs' largest)")
    mi = sub.add_parser("migrate", help="convert a format v1 cache (features once per task) into a new v2 cache (once per image)")
    mi.add_argument("dir", help="the v1 cache directory (read only)")
    mi.add_argument("--out", required=True, help="the new v2 cache directory (must not exist)")
    mi.add_argument("--shard-size", type=int, default=None, help="samples per shard of the new cache (default: the old cache's largest shard)")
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


def _build(args: argparse.Namespace) -> int:
    from iga_jax import encoders
    from iga_jax.cache import FeatureCache
    from iga_jax.data.cache_build import build_cache, check_files, in_shard, parse_shard, read_records

    cfg = config_lib.get_config(args.config, args.overrides)
    e = cfg.encoders
    shard = parse_shard(args.shard)
    batch = args.batch or e.batch
    if batch <= 0:
        raise CacheError(f"--batch: expected a positive integer, found {batch}")
    records = list(read_records(args.data))  # validate the records and files before loading any model
    check_files([r for r in records if in_shard(r.image_id, shard)])
    threads = args.threads or e.threads
    size = e.image_size if args.image_size is None else args.image_size
    vision = encoders.load_vision(args.vision or e.vision, image_size=size, threads=threads)
    text = encoders.load_text(args.text or e.text, threads=threads, push_goal=e.push_goal)
    have = (tuple(vision.grid), text.dim)
    # Widths the config leaves to the cache (0) are these encoders'; the map size follows from them.
    m = cfg.model.with_widths(vision.grid[0], vision.grid[2], text.dim)
    want = ((m.feat_hw, m.feat_hw, m.feat_dim), m.text_dim)
    if want != have:
        # The cache is valid for any decoder of these widths; say how to train on it.
        print(f"note: config {cfg.name!r} expects features {want[0]} and text {want[1]}, these encoders give {have[0]} and "
              f"{have[1]}; train with model.feat_hw={have[0][0]} model.feat_dim={have[0][2]} model.text_dim={have[1]}")
    meta = {"builder": "iga cache build", "data": str(args.data), "shard": f"{shard[0]}/{shard[1]}", "config": cfg.name}
    r = build_cache(records, args.out, vision=vision, text=text, map_hw=m.map_hw, shard_size=cfg.data.shard_size,
                    batch=batch, shard=shard, meta=meta, progress=True)
    info = FeatureCache(args.out).info()
    print(f"{args.out}: added {r['added']} samples ({r['images']} images), skipped {r['skipped']} already cached; "
          f"now {info['samples']} samples {info['splits']}, {info['bytes_per_sample'] / 1e3:.1f} kB per sample")
    return 0


def run(args: argparse.Namespace) -> int:
    from iga_jax.cache import FeatureCache

    if args.action == "build":
        return _build(args)
    if args.action == "merge":
        if args.overrides:
            raise CacheError(f"merge takes no config overrides, found {' '.join(args.overrides)}")
        from iga_jax.data.cache_build import merge_caches

        info = merge_caches(args.parts, args.out, shard_size=args.shard_size)
        print(f"merged {len(args.parts)} caches into {args.out}: {info['samples']} samples {info['splits']}")
        return 0
    if args.action == "migrate":
        if args.overrides:
            raise CacheError(f"migrate takes no config overrides, found {' '.join(args.overrides)}")
        from iga_jax.cache.migrate import migrate

        info = migrate(args.dir, args.out, shard_size=args.shard_size)
        print(f"migrated {args.dir} to {args.out} (v2): {info['samples']} samples on {info['images']} feature rows, "
              f"{info['bytes'] / 1e6:.1f} MB")
        return 0
    if args.action == "synth":
        cfg = config_lib.get_config(args.config, args.overrides)
        if cfg.model.unresolved:
            raise CacheError(f"config {cfg.name!r} leaves model.{cfg.model.unresolved[0]} to the cache; a synthetic cache needs "
                             f"it given, e.g. {' '.join(f'model.{n}=N' for n in cfg.model.unresolved)}")
        out = Path(args.out)
        if out.exists() and any(out.iterdir()):
            if not args.overwrite:
                raise CacheError(f"{out} exists; pass --overwrite to replace it")
            shutil.rmtree(out)
        from iga_jax.data.synth_cache import build_synthetic_cache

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
    print(f"  samples: {info['samples']}  images: {info['images']}  splits: {info['splits']}  shards: {info['shards']}  instructions: {info['instructions']}")
    print(f"  seen/unseen groups: {info['groups']}")
    print(f"  shapes: vision {info['shapes']['vision']}  text {info['shapes']['text']}  map {info['shapes']['map']}")
    print(f"  bytes: {info['bytes'] / 1e6:.1f} MB  ({info['bytes_per_sample'] / 1e3:.1f} kB per sample)")
    for role, fp in info["encoders"].items():
        sha = (fp.get("weights_sha256") or "")[:12] or "-"
        print(f"  {role} encoder: {fp.get('name')}  weights {fp.get('weights_id')} (sha256 {sha})  "
              f"input {fp.get('input_size')}  out {fp.get('output_shape')} {fp.get('output_dtype')}")
    return 0
