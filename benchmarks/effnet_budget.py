"""Offline top-1 / sensitivity on the evaluation scenes against training steps, per vision feature cache.

    python benchmarks/effnet_budget.py --eval-cache D/c_eval --out D/budget.jsonl \
        --run NAME=CACHE:STEPS[:SEED] [--run ...] [--workdir D/budget_runs]

Each --run trains config `demo` (widths from the cache) for STEPS on CACHE with seed SEED (default
0), then evaluates the last checkpoint offline (train/evaluate.offline_eval) on the evaluation-scene
cache, whose samples carry object/instruction seen/unseen tags. One JSON row per run is appended
to --out (a rerun skips rows already there) and a table is printed: top-1 hit overall and per
group, instruction sensitivity, KLD, the wall time of training and the load average around it.
docs/BENCHMARKS.md ("EfficientNet-Lite0 vision features") records what it printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's iga_jax, not an installed one


def _load() -> str:
    return Path("/proc/loadavg").read_text().split()[0]


def run_one(name: str, cache: str, steps: int, seed: int, eval_cache: str, workdir: Path, extra: list[str]) -> dict:
    from iga_jax import config
    from iga_jax.train.evaluate import offline_eval
    from iga_jax.train.trainer import train

    over = [f"train.steps={steps}", f"train.seed={seed}", "train.eval_every=0", f"train.ckpt_every={steps}",
            "train.progress=false", *extra]
    cfg = config.get_config("demo", over)
    load0, t0 = _load(), time.perf_counter()
    train(cfg, workdir / name, cache, overwrite=True)
    secs = time.perf_counter() - t0
    rep = offline_eval(workdir / name, eval_cache)
    g = rep["groups"]

    def top1(k):
        return None if k not in g else round(g[k]["top1_hit"], 3)

    return {
        "name": name, "cache": cache, "steps": steps, "seed": seed, "overrides": extra, "train_s": round(secs, 1),
        "load_before": load0, "load_after": _load(),
        "top1_all": top1("all"),
        "top1_seen": top1("seen-object/seen-instruction"),
        "top1_unseen_obj": top1("unseen-object/seen-instruction"),
        "top1_unseen_instr": top1("seen-object/unseen-instruction"),
        "top1_unseen_both": top1("unseen-object/unseen-instruction"),
        "sensitivity": g["all"]["instruction_sensitivity"],
        "kld": round(g["all"]["kld"], 3),
        "groups_n": {k: v["n"] for k, v in g.items()},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--eval-cache", required=True, help="feature cache of the evaluation scenes (same encoders as the runs)")
    p.add_argument("--out", required=True, help="JSONL file the rows are appended to (existing names are skipped)")
    p.add_argument("--run", action="append", required=True, metavar="NAME=CACHE:STEPS[:SEED]", help="one training run")
    p.add_argument("--workdir", default=None, help="where the run directories go (default: beside --out)")
    p.add_argument("--override", action="append", default=[], help="extra config override for every run")
    args = p.parse_args()
    out = Path(args.out)
    workdir = Path(args.workdir) if args.workdir else out.parent / "budget_runs"
    done = {json.loads(ln)["name"] for ln in out.read_text().splitlines()} if out.exists() else set()
    for item in args.run:
        name, _, rest = item.partition("=")
        cache, steps, *seed = rest.split(":")
        if name in done:
            continue
        row = run_one(name, cache, int(steps), int(seed[0]) if seed else 0, args.eval_cache, workdir, args.override)
        with open(out, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)
    print("| run | steps | top-1 all | seen | unseen obj | unseen instr | unseen both | sensitivity | KLD | train s | load |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for ln in out.read_text().splitlines():
        r = json.loads(ln)
        print(f"| {r['name']} | {r['steps']} | {r['top1_all']} | {r['top1_seen']} | {r['top1_unseen_obj']} | {r['top1_unseen_instr']} | "
              f"{r['top1_unseen_both']} | {r['sensitivity']:.2f} | {r['kld']} | {r['train_s']} | {r['load_before']}->{r['load_after']} |")


if __name__ == "__main__":
    main()
