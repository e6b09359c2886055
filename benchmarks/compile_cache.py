"""Compile time of the b32 train step, cold and with the persistent XLA compilation cache warm.

    .venv/bin/python benchmarks/compile_cache.py [--config b32] [--batch 8]

Runs two fresh interpreters against one empty cache directory: the first compiles and fills
the cache, the second should load the executable from it (what `iga train --compile-cache`
gives CI and reruns).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
import numpy as np
from flax import nnx
from iga_jax import config
from iga_jax.train.trainer import make_optimizer, train_step
cfg = config.get_config(sys.argv[2])
m = cfg.model
b = int(sys.argv[3])
model = m.create(0)
opt = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
data = {"vision": np.zeros((b, m.feat_hw, m.feat_hw, m.feat_dim), np.float32),
        "text": np.zeros((b, m.text_dim), np.float32), "target": np.ones((b, m.map_hw, m.map_hw), np.float32)}
t = time.perf_counter()
compiled = train_step.lower(model, opt, data).compile()
print(json.dumps({"compile_s": time.perf_counter() - t}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="b32", help="config to compile")
    p.add_argument("--batch", type=int, default=8, help="batch size of the compiled step")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as cache:
        runs = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", CHILD, cache, args.config, str(args.batch)], capture_output=True, text=True, check=True)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1])["compile_s"])
    print(f"{args.config} batch {args.batch}: train-step compile cold {runs[0]:.2f} s, from the warm persistent cache {runs[1]:.2f} s")


if __name__ == "__main__":
    main()
