"""Time to quality: wall time and steps until offline top-1 on the evaluation scenes reaches a threshold.

    python benchmarks/time_to_quality.py --train-cache D/cache_aug --eval-cache D/cache_eval \
        --threshold 0.5 --eval-every 50 --max-steps 1000 [--frameworks jax torch] [--seeds 0,1,2] [OVERRIDE ...]

What users wait for is not samples per second but the wall time until the model is good, with the
data pipeline, evaluation and checkpoints included. For each framework this trains config `demo`
(`--config`; widths from the cache, then any `section.field=value` OVERRIDEs) on the train split of
`--train-cache`, and every `--eval-every` steps computes top-1 hit (metrics.summarize) over every
sample of `--eval-cache` (the six evaluation scenes' tasks, all splits and groups together). It
stops at the first evaluation at or above `--threshold`, or after `--max-steps`
(which is also `train.steps`, so the warmup-cosine schedule is the one such a run would use).

Both frameworks get the same everything but the framework:
  - data: data/loader.py `train_dataset` (seeded shuffle, batch `train.batch_size`), one iterator
    each, so the same batches in the same order; evaluation through `eval_batches`;
  - initial weights: the JAX model at `train.seed`, copied into the PyTorch twin
    (benchmarks/torch_reference.py, checked against the JAX forward by tests/test_torch_reference.py);
  - optimiser: global-norm clip `train.grad_clip`, AdamW (`train.weight_decay`, betas 0.9/0.999,
    eps 1e-8) with the learning rate of train/trainer.py's optax schedule at every step;
  - checkpoints every `train.ckpt_every` steps: JAX through train/checkpoint.py (orbax, async, as
    the trainer saves), torch with torch.save of model and optimiser state.
"jax" is the shipped train step (train/trainer.py `train_step`, jitted, donated); "torch" is eager
PyTorch (torch.compile is not run here; benchmarks/train_throughput.py times its step), with
denormals flushed to zero like XLA:CPU (`--torch-denormals keep` for PyTorch's default: the
softmax over the map drives ~5% of the backward pass's values into the denormal range).

The clock starts before the first batch is read and includes everything after: compilation, data,
steps, evaluation and checkpoints (evaluation and checkpoint seconds are also reported apart).

Fairness on a shared machine (both are defaults, both can be turned off):
  - `--schedule lockstep` runs the frameworks side by side, `--turn-steps` steps (with their data,
    checkpoints and evaluations) of each in turn, each on its own clock: a change in the machine's
    speed during the run (this VM's step time moves 230-370 ms within minutes) then falls on both
    alike, as in train_throughput.py's interleaving. Turns of whole evaluation intervals (100
    steps, ~25 s) were tried first and still let the two see different stretches of it: in three
    runs of one code the ratio spread 0.73-0.87x. `sequential` trains one to the end, then the next.
  - Both caches' files are read once before any clock starts (`--no-warm-pages` skips it), so the
    first framework does not pay for reading cold pages from disk that the second then finds in
    the page cache.
`--compile-cache DIR` gives the JAX run `iga train`'s persistent compilation cache (the trainer's
default is on, ~/.cache/iga-jax/xla): the first run with an empty DIR is a cold compile, every later
one a warm start. Without it every run compiles cold.
`--seeds 0,1,2` runs the whole comparison once per train.seed, each in a fresh process, and prints
every seed and the median ratio. One seed is not enough: the first evaluation at or above the
threshold moves with float rounding, and one evaluation interval either way moved a single seed's
ratio by up to 0.3 (0.50-0.87x for codes whose same-step walls were 0.70-0.82, docs/history/
2026-12-22-gated-layers.md).
Prints one JSON line per framework and a markdown table; `--out FILE` appends the JSON rows.
Record the load average (printed) beside any number: on a shared machine it moves the wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's iga_jax, not an installed one
sys.path.insert(0, str(Path(__file__).resolve().parent))  # torch_reference lives beside this script


def _load() -> str:
    return Path("/proc/loadavg").read_text().split()[0]


def eval_top1(forward, cache, batch: int) -> float:
    """top-1 hit over every sample of `cache` (all splits in cache order), batches padded to `batch`."""
    from iga_jax import metrics
    from iga_jax.data.loader import eval_batches

    preds, regions, targets, ids = [], [], [], []
    for split in [s for s in ("train", "val", "test") if cache.manifest.get("splits", {}).get(s)]:
        for b in eval_batches(cache, split, batch):
            n = len(b["vision"])
            pad = batch - n
            v, t = b["vision"], b["text"]
            if pad:  # one compiled shape for the JAX forward
                v = np.concatenate([v, np.zeros((pad, *v.shape[1:]), v.dtype)])
                t = np.concatenate([t, np.zeros((pad, *t.shape[1:]), t.dtype)])
            preds.append(metrics.softmax_map(np.asarray(forward(v, t))[:n]))
            regions.append(b["region"])
            targets.append(b["target"])
        ids.append(cache.meta("image_id")[cache.indices(split)])
    s = metrics.summarize(np.concatenate(preds), np.concatenate(targets), np.concatenate(regions), np.concatenate(ids))
    return float(s["top1_hit"])


def warm_pages(*dirs: str) -> tuple[float, int]:
    """Reads every file under `dirs` once (into the page cache); returns (seconds, bytes)."""
    t, n = time.perf_counter(), 0
    for d in dirs:
        for f in sorted(Path(d).rglob("*")):
            if f.is_file():
                with open(f, "rb") as fh:
                    while chunk := fh.read(1 << 24):
                        n += len(chunk)
    return time.perf_counter() - t, n


class Loop:
    """One framework's training, evaluation every K and checkpoints, on its own clock.

    `tick()` runs one step (with its batch, checkpoint and evaluation) and adds its seconds to this
    run's clock, so runs can go one after the other (`finish`) or side by side, --turn-steps of
    each in turn (the lockstep schedule), each charged only its own time."""

    def __init__(self, name: str, args: argparse.Namespace, cfg, train_cache, eval_cache, ckpt_dir: Path):
        self.name, self.args, self.cfg = name, args, cfg
        self.train_cache, self.eval_cache, self.ckpt_dir = train_cache, eval_cache, ckpt_dir

    def time_eval(self, forward, n: int) -> dict[str, Any]:
        """Seconds of `n` evaluations of the untrained model: the first includes JAX's compile of the forward."""
        secs = []
        for _ in range(n):
            t = time.perf_counter()
            eval_top1(forward, self.eval_cache, self.cfg.train.eval_batch)
            secs.append(round(time.perf_counter() - t, 2))
        return {"framework": self.name, "eval_seconds": secs, "eval_samples": self.eval_cache.count, "load": _load()}

    def start(self, step_fn, forward, save) -> None:
        from iga_jax.data.loader import train_dataset

        self.step_fn, self.forward, self.save = step_fn, forward, save
        tc = self.cfg.train
        t = time.perf_counter()
        self.it = iter(train_dataset(self.train_cache, "train", tc.batch_size, tc.seed))
        self.clock = time.perf_counter() - t  # the loader's setup counts too
        self.evals, self.eval_s, self.ckpt_s, self.reached, self.step = [], 0.0, 0.0, None, 0
        self.done = False
        self.load0 = _load()

    def tick(self) -> None:
        """One step, its checkpoint and its evaluation, timed onto this run's clock (nothing once done)."""
        if self.done:
            return
        tc = self.cfg.train
        t0 = time.perf_counter()
        self.step += 1
        step = self.step
        loss = self.step_fn(next(self.it), step)
        if not np.isfinite(loss):
            raise RuntimeError(f"{self.name}: non-finite loss {loss} at step {step}")
        if step % tc.ckpt_every == 0:
            t = time.perf_counter()
            self.save(step, self.it.get_state())
            self.ckpt_s += time.perf_counter() - t
        if step % self.args.eval_every == 0 or step == tc.steps:
            t = time.perf_counter()
            top1 = eval_top1(self.forward, self.eval_cache, tc.eval_batch)
            dt = time.perf_counter() - t
            self.eval_s += dt
            wall = self.clock + time.perf_counter() - t0
            self.evals.append({"step": step, "top1": round(top1, 4), "wall_s": round(wall, 1), "eval_s": round(dt, 1), "loss": round(loss, 4)})
            print(f"{self.name}: step {step} top-1 {top1:.3f} loss {loss:.4f} at {wall:.0f} s", file=sys.stderr)
            if top1 >= self.args.threshold:
                self.reached, self.done = step, True
        self.clock += time.perf_counter() - t0
        self.done = self.done or step == tc.steps
        if self.done:
            self.load1 = _load()  # when this run ended, not when the last one did

    def finish(self) -> None:
        while not self.done:
            self.tick()

    def result(self) -> dict[str, Any]:
        return {"framework": self.name, "threshold": self.args.threshold, "reached_at_step": self.reached,
                "steps_run": self.step, "wall_s": round(self.clock, 1), "eval_s": round(self.eval_s, 1), "ckpt_s": round(self.ckpt_s, 1),
                "final_top1": self.evals[-1]["top1"] if self.evals else None, "evals": self.evals,
                "load_before": self.load0, "load_after": self.load1}


def setup_jax(loop: Loop):
    """Starts `loop` on the shipped JAX step; returns (close, impl). The model and optimiser are built
    off the clock (as the twin's are); the first step's compile is on it."""
    import jax
    from flax import nnx

    from iga_jax.train.checkpoint import Checkpointer
    from iga_jax.train.evaluate import _forward
    from iga_jax.train.trainer import make_optimizer, train_step

    if loop.args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", loop.args.compile_cache)  # as iga train sets it
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    cfg = loop.cfg
    model = cfg.model.create(cfg.train.seed)
    optimizer = nnx.Optimizer(model, make_optimizer(cfg.train)[0], wrt=nnx.Param)
    ckpt = Checkpointer(loop.ckpt_dir / "jax", keep=cfg.train.keep_ckpts)

    def step_fn(batch, step):
        loss, _ = train_step(model, optimizer, {k: batch[k] for k in ("vision", "text", "target")})
        return float(loss)  # the trainer syncs every step too (its NaN guard)

    def save(step, data_state):
        ckpt.save(step, params=nnx.to_pure_dict(nnx.state(model, nnx.Param)), opt=nnx.to_pure_dict(nnx.state(optimizer)),
                  data=data_state, meta={"step": step})

    def forward(v, t):
        return _forward(model, v, t)

    def close():
        try:
            ckpt.wait()
        finally:
            ckpt.close()

    if loop.args.time_eval:
        ckpt.close()
        return loop.time_eval(forward, loop.args.time_eval)
    loop.start(step_fn, forward, save)
    cache = f", compilation cache {loop.args.compile_cache}" if loop.args.compile_cache else ", no compilation cache"
    return close, f"jax {jax.__version__} (train/trainer.py train_step{cache})"


def setup_torch(loop: Loop, threads: int):
    """Starts `loop` on the PyTorch twin (eager); returns (close, impl)."""
    import torch
    import torch_reference as tr

    # XLA:CPU computes with denormals flushed to zero; the twin does the same unless told to keep
    # them (a denormal operand costs an x86 core a microcode assist; docs/history/).
    # Set before torch's first parallel op: its worker threads inherit the mode when they start.
    torch.set_flush_denormal(loop.args.torch_denormals == "flush")
    torch.set_num_threads(threads)
    cfg = loop.cfg
    tc = cfg.train
    net = tr.from_jax(cfg.model, cfg.model.create(tc.seed))  # the JAX run's initial weights
    opt, train_step = tr.make_train_step(net, tc)
    (loop.ckpt_dir / "torch").mkdir(parents=True, exist_ok=True)

    def step_fn(batch, step):
        return train_step(*(torch.from_numpy(batch[k]) for k in ("vision", "text", "target")), step)

    def forward(v, t):
        with torch.no_grad():
            return net(torch.from_numpy(v), torch.from_numpy(t)).numpy()

    def save(step, data_state):
        torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "step": step, "data": data_state}, loop.ckpt_dir / "torch" / f"{step}.pt")

    if loop.args.time_eval:
        return loop.time_eval(forward, loop.args.time_eval)
    loop.start(step_fn, forward, save)
    impl = f"torch {torch.__version__} eager, {threads} threads, denormals {loop.args.torch_denormals} (benchmarks/torch_reference.py)"
    return (lambda: None), impl


def _without_seeds(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--seeds":
            skip = True
        elif not a.startswith("--seeds="):
            out.append(a)
    return out


def run_seeds(seeds: list[int], args) -> int:
    """This script once per seed (train.seed=S), each in a fresh process; prints each seed's row and the median ratio."""
    import statistics

    base = _without_seeds(sys.argv[1:])  # each child's own --out comes last and wins; its rows are copied to --out below
    table = []
    with tempfile.TemporaryDirectory(prefix="ttq-seeds-") as tmp:
        for seed in seeds:
            rows_file = Path(tmp) / f"seed{seed}.jsonl"
            cmd = [sys.executable, os.path.abspath(__file__), *base, "--out", str(rows_file), f"train.seed={seed}"]
            print(f"seed {seed}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
            if subprocess.run(cmd).returncode != 0 or not rows_file.exists():
                print(f"error: the run for train.seed={seed} failed (its output is above)", file=sys.stderr)
                return 1
            rows = {r["framework"]: r for r in map(json.loads, rows_file.read_text().splitlines())}
            if args.out:
                with open(args.out, "a") as f:
                    f.writelines(json.dumps(r) + "\n" for r in rows.values())
            table.append((seed, rows["jax"], rows["torch"]))
    print("| train.seed | JAX reached at step | JAX wall (s) | torch reached at step | torch wall (s) | JAX / torch | load before→after |")
    print("|---|---|---|---|---|---|---|")
    ratios = []
    for seed, j, t in table:
        ratio = j["wall_s"] / t["wall_s"] if j["reached_at_step"] and t["reached_at_step"] else None
        if ratio is not None:
            ratios.append(ratio)
        print(f"| {seed} | {j['reached_at_step'] or 'not reached'} | {j['wall_s']} | {t['reached_at_step'] or 'not reached'} | {t['wall_s']} | "
              f"{f'{ratio:.2f}x' if ratio is not None else '-'} | {j['load_before']}→{t['load_after']} |")
    if len(ratios) == len(table):
        print(f"JAX wall / torch wall over {len(table)} seeds: median {statistics.median(ratios):.2f}x "
              f"(range {min(ratios):.2f}-{max(ratios):.2f}; target <= 0.8x)")
    else:
        print(f"JAX wall / torch wall: not every seed reached the threshold in both frameworks ({len(ratios)} of {len(table)})")
    return 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train-cache", required=True, help="feature cache to train on (its 'train' split), e.g. the demo's cache_aug")
    p.add_argument("--eval-cache", required=True, help="feature cache of the evaluation scenes; top-1 is over all of its samples")
    p.add_argument("--threshold", type=float, required=True, help="offline top-1 hit (0..1) that counts as 'good'; pick it from what the default model reaches")
    p.add_argument("--eval-every", type=int, default=50, help="steps between evaluations on --eval-cache (their time is counted); default 50")
    p.add_argument("--max-steps", type=int, default=1000, help="give up after this many steps; also train.steps, the schedule's length (default 1000, the demo's budget)")
    p.add_argument("--config", default="demo", help="registry config (default demo: batch 16, lr 2e-3, widths from the cache)")
    p.add_argument("--frameworks", nargs="+", choices=["jax", "torch"], default=["jax", "torch"], help="which to run, in this order (default: jax torch)")
    p.add_argument("--torch-threads", type=int, default=os.cpu_count() or 1, help="torch.set_num_threads for the twin (default: all CPUs, as JAX uses)")
    p.add_argument("--torch-denormals", choices=["flush", "keep"], default="flush",
                   help="torch.set_flush_denormal for the twin: flush (default) as XLA:CPU does, or keep (PyTorch's default)")
    p.add_argument("--time-eval", type=int, default=0, metavar="N",
                   help="instead of training, time N evaluations of the untrained model per framework (the first includes JAX's compile)")
    p.add_argument("--schedule", choices=["lockstep", "sequential"], default="lockstep",
                   help="lockstep (default): --turn-steps steps of each framework in turn, each on its own clock, so a drift in "
                        "the machine's speed falls on both; sequential: one framework to the end, then the next")
    p.add_argument("--turn-steps", type=int, default=10, help="lockstep: steps of one framework before the other's turn (default 10, a few seconds)")
    p.add_argument("--no-warm-pages", action="store_true", help="do not read the caches' files into the page cache before the clocks start")
    p.add_argument("--compile-cache", default="", metavar="DIR",
                   help="persistent XLA compilation cache for the JAX run, as iga train's --compile-cache (default: none, a cold compile)")
    p.add_argument("--seeds", default="", metavar="S,S,...",
                   help="run the whole comparison once per train.seed (each in its own process, so each JAX run compiles cold) and "
                        "report every seed and the median ratio: the step at which a run first reaches --threshold moves with "
                        "float rounding, so one seed's ratio can be one evaluation interval off (docs/history/2026-12-22-gated-layers.md)")
    p.add_argument("--out", default=None, help="append the JSON rows to this file")
    p.add_argument("--workdir", default=None, help="where checkpoints go (default: a temporary directory, removed after)")
    p.add_argument("overrides", nargs="*", metavar="OVERRIDE", help="config overrides section.field=value, e.g. train.lr=3e-3 train.ckpt_every=100")
    args = p.parse_intermixed_args()  # the children of --seeds get train.seed= after any option
    if args.eval_every < 1 or args.max_steps < 1 or args.turn_steps < 1:
        p.error("--eval-every, --max-steps and --turn-steps must be >= 1")
    if args.seeds:
        try:
            seeds = [int(v) for v in args.seeds.split(",")]
        except ValueError:
            p.error(f"--seeds: expected comma-separated integers like 0,1,2, found {args.seeds!r}")
        if any(o.startswith("train.seed=") for o in args.overrides):
            p.error("--seeds sets train.seed; drop the train.seed= override")
        if args.time_eval or set(args.frameworks) != {"jax", "torch"}:
            p.error("--seeds compares the two frameworks: it needs --frameworks jax torch and no --time-eval")
        sys.exit(run_seeds(seeds, args))

    from iga_jax import config as config_lib
    from iga_jax.cache import FeatureCache
    from iga_jax.train.trainer import widths_from_cache

    train_cache, eval_cache = FeatureCache(args.train_cache), FeatureCache(args.eval_cache)
    cfg = config_lib.get_config(args.config, [*args.overrides, f"train.steps={args.max_steps}"])
    cfg = widths_from_cache(cfg, train_cache)
    m = cfg.model
    for c in (train_cache, eval_cache):
        c.check_model(m.feat_hw, m.feat_dim, m.text_dim, m.map_hw, where=f"config {cfg.name!r}")
    if not args.no_warm_pages:
        secs, nbytes = warm_pages(args.train_cache, args.eval_cache)
        print(f"read both caches into the page cache first: {nbytes / 1e6:.0f} MB in {secs:.1f} s", file=sys.stderr)
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="ttq-"))
    rows = []
    try:
        loops, closers, impls = [], [], []
        for fw in args.frameworks:
            d = work / fw
            shutil.rmtree(d, ignore_errors=True)
            loop = Loop(fw, args, cfg, train_cache, eval_cache, d)
            out = setup_jax(loop) if fw == "jax" else setup_torch(loop, args.torch_threads)
            if args.time_eval:
                print(json.dumps(out))
                continue
            close, impl = out
            if args.schedule == "sequential":
                loop.finish()
            loops.append(loop)
            closers.append(close)
            impls.append(impl)
        while any(not lp.done for lp in loops):  # lockstep: --turn-steps steps of each unfinished run in turn
            for lp in loops:
                for _ in range(args.turn_steps):
                    lp.tick()
        for close in closers:
            close()
        for loop, impl in zip(loops, impls, strict=True):
            row = {**loop.result(), "impl": impl, "schedule": args.schedule, "warm_pages": not args.no_warm_pages}
            row.update(config=cfg.name, overrides=args.overrides, train_cache=str(Path(args.train_cache).resolve()),
                       eval_cache=str(Path(args.eval_cache).resolve()), eval_every=args.eval_every, max_steps=args.max_steps,
                       machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
            rows.append(row)
            print(json.dumps(row))
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")
    finally:
        if not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    if args.time_eval:
        return
    print("| framework | threshold | reached at step | wall (s) | of which eval (s) | ckpt (s) | final top-1 | load before→after |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        reached = r["reached_at_step"] if r["reached_at_step"] is not None else f"not in {r['steps_run']}"
        print(f"| {r['framework']} | {r['threshold']} | {reached} | {r['wall_s']} | {r['eval_s']} | {r['ckpt_s']} | {r['final_top1']} | "
              f"{r['load_before']}→{r['load_after']} |")
    jax_row = next((r for r in rows if r["framework"] == "jax"), None)
    torch_row = next((r for r in rows if r["framework"] == "torch"), None)
    if jax_row and torch_row and jax_row["reached_at_step"] and torch_row["reached_at_step"]:
        print(f"JAX wall / torch wall: {jax_row['wall_s'] / torch_row['wall_s']:.2f}x (target <= 0.8x)")


if __name__ == "__main__":
    main()
