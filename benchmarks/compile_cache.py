"""Compile time of the b32 train step, cold and with the persistent XLA compilation cache warm.

    .venv/bin/python benchmarks/compile_cache.py [--config b32] [--batch 8]

Runs two fresh interpreters against one empty cache directory: the first compiles and fills
the cache, the second should load the executable from it (what `iga train --compile-cache`
gives CI and reruns). The cache's train-step entries are counted after each: a second run that adds none
and compiles faster loaded the step from the cache. `--set model.conv_impl=lax` (any config
override, repeatable) compares a step without the oneDNN FFI custom calls.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from _timing import machine_line  # this script's folder is on sys.path

CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
import numpy as np
from flax import nnx
from iga_jax import config
from iga_jax.train.trainer import make_optimizer, train_step
cfg = config.get_config(sys.argv[2], json.loads(sys.argv[4]))
m = cfg.model
b = int(sys.argv[3])
model = m.create(0)
opt = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
data = {"vision": np.zeros((b, m.feat_hw, m.feat_hw, m.feat_dim), np.float32),
        "text": np.zeros((b, m.text_dim), np.float32), "target": np.ones((b, m.map_hw, m.map_hw), np.float32)}
t = time.perf_counter()
compiled = train_step.lower(model, opt, data).compile()
print(json.dumps({"compile_s": time.perf_counter() - t, "conv_impl": model.conv_impl}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="b32", help="config to compile")
    p.add_argument("--batch", type=int, default=8, help="batch size of the compiled step")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, e.g. model.conv_impl=lax (repeatable)")
    args = p.parse_args()
    print(f"before: {machine_line()}")
    with tempfile.TemporaryDirectory() as cache:
        runs, entries = [], []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", CHILD, cache, args.config, str(args.batch), json.dumps(args.set)],
                                 capture_output=True, text=True)
            if out.returncode != 0:
                sys.exit(f"compile_cache: the child failed: {(out.stderr.strip().splitlines() or ['?'])[-1]}")
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
            # Only the step's own entries: the initialisers' small jits are written or not depending
            # on whether they took the 0.5 s minimum this time.
            entries.append(sum(1 for f in Path(cache).glob("jit_train_step-*") if f.is_file()))
    hit = entries[1] == entries[0] and entries[0] > 0
    print(f"{args.config} batch {args.batch} (conv_impl {runs[0]['conv_impl']}, {' '.join(args.set) or 'no overrides'}): train-step compile "
          f"cold {runs[0]['compile_s']:.2f} s, from the warm persistent cache {runs[1]['compile_s']:.2f} s; "
          f"cache entries {entries[0]} then {entries[1]}: {'hit' if hit else 'MISS (the second run compiled and wrote again)'}")
    print(f"after: {machine_line()}")


if __name__ == "__main__":
    main()
