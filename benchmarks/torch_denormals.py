"""Denormal floats in the PyTorch twin's training, and what flushing them to zero changes.

    python benchmarks/torch_denormals.py --train-cache D/cache_aug --state /tmp/twin300.pt --prepare-steps 300
    python benchmarks/torch_denormals.py --train-cache D/cache_aug --state /tmp/twin300.pt            # where they are
    python benchmarks/torch_denormals.py --train-cache D/cache_aug --state /tmp/twin300.pt --time 5 --denormals keep|flush

XLA:CPU runs with denormals flushed to zero (FTZ/DAZ on its threads); PyTorch on CPU keeps them
unless `torch.set_flush_denormal(True)` is called, and an x86 core handles a denormal operand or
result with a microcode assist that costs ~100 cycles. The softmax over ~9k map pixels becomes
peaked as training proceeds, so exp() of far-off logits lands in the denormal range and the
backward pass (softmax minus target, then every layer's input gradient) carries them.

--prepare-steps N trains the twin like benchmarks/time_to_quality.py (config demo, same data
order, initial weights, AdamW and schedule, `train.steps=--schedule-steps`) for N steps and saves
model, optimiser and the next batch to --state (a benchmark scratch file, torch.save). Then, on
that state: the share of denormal values in the parameters, the AdamW moments, every layer's
activations and the loss's gradient w.r.t. the logits, and all parameter gradients, with
denormals kept. --time K times K train steps from the saved state in this process's --denormals
mode (one mode per process: the mode cannot be switched for threads that already exist), so
alternate processes: keep, flush, keep, flush, ...
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's iga_jax, not an installed one
sys.path.insert(0, str(Path(__file__).resolve().parent))  # torch_reference lives beside this script

TINY = float(np.finfo(np.float32).tiny)  # smallest normal float32, 1.18e-38


def denormal_share(t) -> tuple[int, int]:
    a = t.detach().abs()
    return int(((a > 0) & (a < TINY)).sum()), a.numel()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train-cache", required=True)
    p.add_argument("--state", required=True, help="scratch file for the twin's state after --prepare-steps")
    p.add_argument("--prepare-steps", type=int, default=300)
    p.add_argument("--schedule-steps", type=int, default=1000, help="train.steps of the schedule (time_to_quality's --max-steps)")
    p.add_argument("--prepare-denormals", choices=["flush", "keep"], default="flush", help="while preparing (flush: faster; the state is what matters)")
    p.add_argument("--time", type=int, default=0, metavar="K", help="time K steps per block from the saved state, keep against flush")
    p.add_argument("--denormals", choices=["flush", "keep"], default="keep", help="with --time: this process's mode (one mode per process)")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = p.parse_args()

    import torch
    import torch_reference as tr

    from iga_jax import config as config_lib
    from iga_jax.cache import FeatureCache
    from iga_jax.data.loader import train_dataset
    from iga_jax.train.trainer import widths_from_cache

    cache = FeatureCache(args.train_cache)
    cfg = widths_from_cache(config_lib.get_config("demo", [f"train.steps={args.schedule_steps}"]), cache)
    tc = cfg.train
    state_path = Path(args.state)
    # Before torch's first parallel op: its worker threads take the floating-point mode of the thread that creates them.
    torch.set_flush_denormal((args.prepare_denormals if not state_path.exists() else args.denormals) == "flush")
    torch.set_num_threads(args.threads)
    net = tr.from_jax(cfg.model, cfg.model.create(tc.seed))
    opt, train_step = tr.make_train_step(net, tc)  # time_to_quality.py's twin step

    def step(batch, i):
        return train_step(batch["vision"], batch["text"], batch["target"], i)

    if not state_path.exists():
        it = iter(train_dataset(cache, "train", tc.batch_size, tc.seed))
        for i in range(1, args.prepare_steps + 1):
            b = {k: torch.from_numpy(v) for k, v in next(it).items() if k in ("vision", "text", "target")}
            loss = step(b, i)
            if i % 50 == 0:
                print(f"prepare: step {i} loss {loss:.4f}", file=sys.stderr)
        nxt = {k: torch.from_numpy(v) for k, v in next(it).items() if k in ("vision", "text", "target")}
        torch.save({"model": net.state_dict(), "opt": opt.state_dict(), "batch": nxt, "step": args.prepare_steps}, state_path)
        print(f"saved the twin's state after {args.prepare_steps} steps to {state_path}", file=sys.stderr)
        return

    saved = torch.load(state_path, weights_only=True)
    net.load_state_dict(saved["model"])
    opt.load_state_dict(saved["opt"])
    batch, at = saved["batch"], saved["step"] + 1
    if not args.time:
        # Where the denormals are, with them kept (this process never flushed).
        acts, grads_in = {}, {}
        leaves = [(n, m) for n, m in net.named_modules() if n and not list(m.children())]
        hooks = [m.register_forward_hook(lambda mod, i, o, n=n: acts.__setitem__(n, o)) for n, m in leaves]
        # the gradient each layer passes back to its input (what the next backward conv reads)
        hooks += [m.register_full_backward_hook(lambda mod, gi, go, n=n: grads_in.__setitem__(n, gi[0])) for n, m in leaves]
        logits = net(batch["vision"], batch["text"])
        logits.retain_grad()
        loss = tr.cross_entropy(logits, batch["target"])
        loss.backward()
        for h in hooks:
            h.remove()
        b = logits.shape[0]
        probs = torch.softmax(logits.detach().reshape(b, -1), -1)
        out = {"step": saved["step"], "loss": float(loss.detach()),
               "softmax_probs": denormal_share(probs), "dloss_dlogits": denormal_share(logits.grad),
               "logit_range": [float(logits.detach().min()), float(logits.detach().max())],
               "activations": {n: denormal_share(a) for n, a in acts.items()},
               "input_grads": {n: denormal_share(g) for n, g in grads_in.items() if g is not None},
               "param_grads": {n: denormal_share(q.grad) for n, q in net.named_parameters()},
               "params": {n: denormal_share(q) for n, q in net.named_parameters()},
               "adam_exp_avg_sq": {str(k): denormal_share(v["exp_avg_sq"]) for k, v in opt.state_dict()["state"].items()}}
        print(json.dumps(out, indent=1))
        return

    step(batch, at)  # warm-up
    ts = []
    for k in range(args.time):
        t = time.perf_counter()
        step(batch, at + 1 + k)
        ts.append(time.perf_counter() - t)
    print(json.dumps({"step": saved["step"], "denormals": args.denormals, "steps_timed": args.time,
                      "step_s": [round(t, 4) for t in ts], "median_s": round(statistics.median(ts), 4),
                      "load": open("/proc/loadavg").read().split()[0]}))


if __name__ == "__main__":
    main()
