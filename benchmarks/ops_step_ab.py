"""The demo's train step before and after the ops layer (iga_jax/ops), interleaved in one run.

    .venv/bin/python benchmarks/ops_step_ab.py [--against a291cd6] [--rounds 30] [--steps 2] [--batch 16] [--mesh]

Each tree runs in its own worker process (both are the package `iga_jax`, so they cannot share
one): `--against`'s tree (git archive of that revision into a temporary directory) and this
checkout. The workers build the trainer's own step (iga_jax.train.trainer.train_step: the
default config's oneDNN path, value_and_grad and the optax chain) over the same weights and one
fixed batch of the demo's shapes (24x24x432 features, 384-d text, 96x96 maps), compile and warm
up, then wait. This script asks them in turn, one round at a time, to time `--steps` steps, so
both see the same machine load; it prints each tree's median step and the median of the per-round
ratios (> 1: slower than the baseline). With `--mesh`, two more workers run each tree's step on a
2-device CPU mesh (jax_num_cpu_devices=2, the batch sharded as `iga train --cpu-devices 2` does).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WORKER = r"""
import json, sys, time
root, devices, batch_size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
sys.path.insert(0, root)
import jax
if devices > 1:
    jax.config.update("jax_num_cpu_devices", devices)
import contextlib, pathlib
import numpy as np
from flax import nnx
from iga_jax import config as config_lib
from iga_jax.train import parallel
from iga_jax.train.trainer import make_optimizer, train_step

cfg = config_lib.get_config("demo", ["model.feat_hw=24", "model.feat_dim=432", "model.text_dim=384"])
m, b = cfg.model, batch_size
rng = np.random.default_rng(0)
batch = {"vision": rng.normal(size=(b, m.feat_hw, m.feat_hw, m.feat_dim)).astype(np.float32),
         "text": rng.normal(size=(b, m.text_dim)).astype(np.float32),
         "target": rng.random((b, m.map_hw, m.map_hw)).astype(np.float32)}
mesh = parallel.make_mesh()
model = m.create(0)
optimizer = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
parallel.replicate(model, mesh)
parallel.replicate(optimizer, mesh)
inputs = parallel.shard_batch(batch, mesh)
has_ops = pathlib.Path(root, "iga_jax", "ops").is_dir()  # the trainer sets the mesh there for the ops' shard_map
ctx = (lambda: jax.set_mesh(mesh)) if mesh is not None and has_ops else contextlib.nullcontext

def step():
    with ctx():
        loss, _ = train_step(model, optimizer, inputs)
    return float(loss)

for _ in range(3):
    step()
print(json.dumps({"ready": len(jax.devices())}), flush=True)
for line in sys.stdin:
    n = int(line)
    t = time.perf_counter()
    for _ in range(n):
        step()
    print(json.dumps({"s": (time.perf_counter() - t) / n}), flush=True)
"""


def _worker(tree: Path, devices: int, batch: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the tree's iga_jax, nothing else
    return subprocess.Popen([sys.executable, "-c", WORKER, str(tree), str(devices), str(batch)], cwd=tree, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _ask(p: subprocess.Popen, line: str | None = None) -> dict:
    if line is not None:
        p.stdin.write(line + "\n")
        p.stdin.flush()
    out = p.stdout.readline()
    if not out:
        sys.exit(f"ops_step_ab: a worker died (exit {p.wait()}); see its output above")
    return json.loads(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--against", default="a291cd6", help="git revision of the baseline tree (default a291cd6: before iga_jax/ops)")
    ap.add_argument("--rounds", type=int, default=30, help="alternating rounds (each tree times --steps steps per round)")
    ap.add_argument("--steps", type=int, default=2, help="steps per tree per round")
    ap.add_argument("--batch", type=int, default=16, help="batch size (the demo's: 16)")
    ap.add_argument("--mesh", action="store_true", help="also time this checkout on a 2-device CPU mesh")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="ops_step_ab-") as tmp:
        base = Path(tmp) / "base"
        base.mkdir()
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.against], capture_output=True, check=False)
        if archive.returncode != 0:
            sys.exit(f"ops_step_ab: git archive {args.against} failed: {archive.stderr.decode().strip()}")
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive.stdout, check=True)
        trees = {f"base {args.against}": (base, 1), "ops": (ROOT, 1)}
        if args.mesh:
            trees[f"base {args.against} 2-device mesh"] = (base, 2)
            trees["ops 2-device mesh"] = (ROOT, 2)
        workers = {name: _worker(tree, dev, args.batch) for name, (tree, dev) in trees.items()}
        try:
            for p in workers.values():
                _ask(p)  # compiled and warm
            times = {name: [] for name in workers}
            load0 = open("/proc/loadavg").read().split()[0]
            t0 = time.perf_counter()
            for _ in range(args.rounds):
                for name, p in workers.items():
                    times[name].append(_ask(p, str(args.steps))["s"])
            load1 = open("/proc/loadavg").read().split()[0]
        finally:
            for p in workers.values():
                p.stdin.close()
                p.wait(timeout=60)
    first = next(iter(times))
    print(f"demo train step, batch {args.batch}, {args.rounds} rounds x {args.steps} steps, {time.perf_counter() - t0:.0f} s, "
          f"load {load0} -> {load1}, {os.cpu_count()} cores")
    print(f"| tree | median step (ms) | per-round ratio to {first} (median) |")
    print("|---|---|---|")
    for name, ts in times.items():
        ratio = statistics.median(a / b for a, b in zip(ts, times[first], strict=True))
        print(f"| {name} | {statistics.median(ts) * 1e3:.1f} | {ratio:.3f} |")


if __name__ == "__main__":
    main()
