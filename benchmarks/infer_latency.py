"""Decoder batch-1 latency: ONNX Runtime, jitted JAX and PyTorch, side by side in one process.

    .venv/bin/python benchmarks/infer_latency.py [--config b32] [--runs 30]

The same weights everywhere: the JAX model is exported with export/decoder.py (what `iga export`
ships) and copied into the PyTorch twin (benchmarks/torch_reference.py). Calls are interleaved
round-robin so that load on this shared machine hits every row alike; medians are reported.
ORT rows: graph optimisation level ALL against BASIC, and intra-op threads 1 against all cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="b32", help="registry config of the decoder")
    p.add_argument("--runs", type=int, default=30, help="timed calls per row (medians reported)")
    args = p.parse_args()

    import jax
    import onnxruntime as ort
    import torch
    import torch_reference as tr
    from flax import nnx

    from iga_jax import config
    from iga_jax.export.decoder import export_decoder

    cfg = config.get_config(args.config).model
    model = cfg.create(0)
    x = {k: np.asarray(v) for k, v in cfg.fake_inputs(1).items()}
    fns = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "decoder.onnx"
        export_decoder(model, cfg, path)
        for name, level, threads in (
            ("onnxruntime (opt ALL, 2 threads)", ort.GraphOptimizationLevel.ORT_ENABLE_ALL, os.cpu_count()),
            ("onnxruntime (opt BASIC, 2 threads)", ort.GraphOptimizationLevel.ORT_ENABLE_BASIC, os.cpu_count()),
            ("onnxruntime (opt ALL, 1 thread)", ort.GraphOptimizationLevel.ORT_ENABLE_ALL, 1),
        ):
            so = ort.SessionOptions()
            so.graph_optimization_level = level
            so.intra_op_num_threads = threads
            sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
            fns[name] = lambda s=sess: s.run(None, x)[0]

        # The same weights exported with the other (equivalent) upsampling formulation.
        rep_cfg = dataclasses.replace(cfg, upsample_impl="repeat" if cfg.upsample_impl == "subpixel" else "subpixel")
        rep = rep_cfg.create(0)
        nnx.update(rep, nnx.state(model, nnx.Param))
        rep_path = Path(tmp) / "decoder_alt.onnx"
        export_decoder(rep, rep_cfg, rep_path)
        so = ort.SessionOptions()
        so.intra_op_num_threads = os.cpu_count()
        alt = ort.InferenceSession(str(rep_path), so, providers=["CPUExecutionProvider"])
        fns[f"onnxruntime (opt ALL, 2 threads, upsample_impl={rep_cfg.upsample_impl})"] = lambda: alt.run(None, x)[0]

        fwd = nnx.jit(lambda m, v, t: m(v, t))
        fns["jax jit"] = lambda: np.asarray(jax.block_until_ready(fwd(model, x["vision"], x["text"])))
        torch.set_num_threads(os.cpu_count() or 1)
        tm = tr.from_jax(cfg, model).eval()
        tv, tt = torch.from_numpy(x["vision"]), torch.from_numpy(x["text"])

        def torch_fwd():
            with torch.no_grad():
                return tm(tv, tt).numpy()

        fns["torch eager (no_grad)"] = torch_fwd
        ref = fns["jax jit"]()
        for name, f in fns.items():
            out = f()
            err = float(np.abs(out - ref).max() / max(np.abs(ref).max(), 1e-12))
            assert err < 1e-3, (name, err)
            for _ in range(3):
                f()
        times = {n: [] for n in fns}
        for _ in range(args.runs):
            for n, f in fns.items():
                t = time.perf_counter()
                f()
                times[n].append(time.perf_counter() - t)
    jax_ms = statistics.median(times["jax jit"]) * 1e3
    print(f"{args.config} decoder, batch 1 ({cfg.feat_hw}x{cfg.feat_hw}x{cfg.feat_dim} -> {cfg.map_hw}x{cfg.map_hw}), {args.runs} interleaved runs")
    print("| runtime | median latency (ms) | vs JAX jit |")
    print("|---|---|---|")
    for n, ts in times.items():
        ms = statistics.median(ts) * 1e3
        print(f"| {n} | {ms:.1f} | {jax_ms / ms:.2f}x |")


if __name__ == "__main__":
    main()
