"""ONNX Runtime session options and graph slimming, side by side at batch 1.

    .venv/bin/python benchmarks/onnx_options.py [--config b32] [--runs 20]
    .venv/bin/python benchmarks/onnx_options.py --vision --vision-size 768 --vision-runs 8

The decoder of `--config` (random weights, exported with export/decoder.py as `iga export` does)
is timed under one session per row: graph optimisation level disable/basic/extended/all; 1 and 2
intra-op threads; sequential execution with 1 inter-op thread against parallel execution; thread
spinning on and off; and the file slimmed by onnxslim and simplified by onnxsim (whichever is
installed) against the original. `--vision` adds the OWL-ViT B/32 dense-map tower (random weights,
`owlvit-random:b32`, exported with export/vision.py) at `--vision-size`: default options, opt
BASIC, 1 thread, spinning off, and slimmed; then the controller's per-frame path, the tower and
the decoder back to back, with the default options, 1 thread, and spinning off. Each row is its own session; calls are interleaved, in a fresh
shuffled order each round with a 20 ms gap before each call, so that load on this shared machine
hits every row alike; the first row is repeated as a second session at the end, and the spread
between the two is the noise floor. Medians of wall and of process CPU time (all threads), and the
load average before and after, are printed. Every row's output is checked against the first row.
"""

from __future__ import annotations

import argparse
import collections
import os
import random
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
GAP_S = 0.02  # idle time before each timed call

from _timing import load_line as load  # noqa: E402  (benchmarks/' one helper; this script's folder is on sys.path)
from _timing import machine_line  # noqa: E402


def session(path: Path, *, level: str = "all", intra: int | None = None, inter: int | None = None,
            mode: str = "sequential", spinning: bool | None = None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[level]
    if intra:
        so.intra_op_num_threads = intra
    if inter:
        so.inter_op_num_threads = inter
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL if mode == "sequential" else ort.ExecutionMode.ORT_PARALLEL
    if spinning is not None:
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def nodes(path: Path) -> int:
    import onnx

    return len(onnx.load(str(path), load_external_data=False).graph.node)


def op_counts(path: Path) -> str:
    import onnx

    c = collections.Counter(n.op_type for n in onnx.load(str(path), load_external_data=False).graph.node)
    return ", ".join(f"{k} {v}" for k, v in c.most_common())


def slim_variants(src: Path, out: Path) -> dict[str, Path]:
    """The file through each installed slimmer: {label: path}."""
    import onnx

    found = {}
    try:
        import onnxslim

        t = time.perf_counter()
        p = out / f"{src.stem}_onnxslim.onnx"
        onnx.save_model(onnxslim.slim(onnx.load(str(src))), str(p), save_as_external_data=False)
        print(f"  onnxslim {onnxslim.__version__} on {src.name}: {time.perf_counter() - t:.1f} s", flush=True)
        found[f"onnxslim {onnxslim.__version__}"] = p
    except ImportError:
        print("  onnxslim not installed")
    try:
        import onnxsim

        t = time.perf_counter()
        p = out / f"{src.stem}_onnxsim.onnx"
        model, ok = onnxsim.simplify(onnx.load(str(src)))
        assert ok, "onnxsim could not validate its output"
        onnx.save_model(model, str(p), save_as_external_data=False)
        print(f"  onnxsim {onnxsim.__version__} on {src.name}: {time.perf_counter() - t:.1f} s", flush=True)
        found[f"onnxsim {onnxsim.__version__}"] = p
    except ImportError:
        print("  onnxsim not installed")
    return found


def time_rows(title: str, rows: dict[str, tuple[Path, Callable]], feeds: list[dict[str, np.ndarray]], runs: int,
              creates: int) -> None:
    """rows: label -> (file, factory). Checks, warms, interleaves, prints a markdown table.

    A factory returns one session, or a tuple of sessions that a call runs back to back with
    the matching `feeds` (the controller's vision -> decoder path); the last output is checked.
    """
    sessions, create_ms = {}, {label: [] for label in rows}
    for _ in range(creates):  # session creation (graph load + optimisation), interleaved as well
        for label, (_path, make) in rows.items():
            t = time.perf_counter()
            made = make()
            sessions[label] = made if isinstance(made, tuple) else (made,)
            create_ms[label].append((time.perf_counter() - t) * 1e3)

    def call(label):
        out = None
        for sess, f in zip(sessions[label], feeds, strict=True):
            out = sess.run(None, f)[0]
        return out

    ref_label = next(iter(sessions))
    ref = call(ref_label).astype(np.float64)
    errs = {}
    for label in sessions:
        out = call(label)
        errs[label] = float(np.abs(out.astype(np.float64) - ref).max() / max(float(np.abs(ref).max()), 1e-12))
        assert errs[label] < 1e-4, (label, errs[label])
        call(label)
    times = {label: [] for label in sessions}
    cpu = {label: [] for label in sessions}
    rng = random.Random(0)
    order = list(sessions)
    before = load()
    for _ in range(runs):
        # A fresh order each round: no row always follows the same neighbour (whose intra-op
        # threads may still be spinning), and the gap lets them go idle before the next call.
        rng.shuffle(order)
        for label in order:
            time.sleep(GAP_S)
            c, t = time.process_time(), time.perf_counter()
            call(label)
            times[label].append(time.perf_counter() - t)
            cpu[label].append(time.process_time() - c)
    after = load()
    base = statistics.median(times[ref_label])
    print(f"\n{title}: {runs} runs per row, interleaved in a shuffled order; before: {before}, after: {after}")
    print(f"| session | file nodes | session create (ms, median of {creates}) | median wall (ms) | first row / this | "
          "median CPU, all threads (ms) | max rel. err vs first row |")
    print("|---|---|---|---|---|---|---|")
    for label, ts in times.items():
        med = statistics.median(ts)
        print(f"| {label} | {nodes(rows[label][0])} | {statistics.median(create_ms[label]):.0f} | {med * 1e3:.1f} | "
              f"{base / med:.2f}x | {statistics.median(cpu[label]) * 1e3:.0f} | {errs[label]:.1e} |")


def decoder_rows(path: Path, slims: dict[str, Path]) -> dict[str, tuple[Path, Callable]]:
    n = os.cpu_count() or 1
    rows: dict[str, tuple[Path, Callable]] = {
        f"default: opt ALL, {n} threads, sequential": (path, lambda: session(path, intra=n)),
        "opt DISABLE": (path, lambda: session(path, level="disable", intra=n)),
        "opt BASIC": (path, lambda: session(path, level="basic", intra=n)),
        "opt EXTENDED": (path, lambda: session(path, level="extended", intra=n)),
        "opt ALL, intra 1": (path, lambda: session(path, intra=1)),
        **({} if n == 2 else {"opt ALL, intra 2": (path, lambda: session(path, intra=2))}),
        "opt ALL, intra 2, inter 1, sequential": (path, lambda: session(path, intra=2, inter=1, mode="sequential")),
        "opt ALL, intra 2, inter 2, parallel": (path, lambda: session(path, intra=2, inter=2, mode="parallel")),
        "opt ALL, intra 2, spinning off": (path, lambda: session(path, intra=2, spinning=False)),
    }
    for label, p in slims.items():
        rows[f"{label} file, opt ALL, intra 2"] = (p, lambda p=p: session(p, intra=2))
        rows[f"{label} file, opt BASIC, intra 2"] = (p, lambda p=p: session(p, level="basic", intra=2))
    # The first row again, as a separate session: the spread between the two is the noise floor.
    rows["default again (noise check)"] = (path, lambda: session(path, intra=n))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="b32", help="registry config of the decoder")
    p.add_argument("--runs", type=int, default=20, help="timed decoder calls per row (medians reported)")
    p.add_argument("--creates", type=int, default=5, help="session creations per decoder row (median reported)")
    p.add_argument("--vision", action="store_true", help="also time the OWL-ViT B/32 tower (random weights; slow)")
    p.add_argument("--vision-size", type=int, default=768, help="input side of the vision tower in pixels")
    p.add_argument("--vision-runs", type=int, default=8, help="timed vision calls per row")
    args = p.parse_args()

    import onnxruntime as ort

    from iga_jax import config
    from iga_jax.export.decoder import export_decoder

    print(f"onnxruntime {ort.__version__}; {machine_line()}", flush=True)
    cfg = config.get_config(args.config).model
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dec = tmp / "decoder.onnx"
        export_decoder(cfg.create(0), cfg, dec)
        slims = slim_variants(dec, tmp)
        print(f"  decoder ops, original: {op_counts(dec)}")
        for label, sp in slims.items():
            print(f"  decoder ops, {label}: {op_counts(sp)}")
        feeds = {k: np.asarray(v) for k, v in cfg.fake_inputs(1, seed=3).items()}
        dec_feeds = feeds
        time_rows(f"{args.config} decoder, batch 1 ({cfg.feat_hw}x{cfg.feat_hw}x{cfg.feat_dim} + {cfg.text_dim} -> "
                  f"{cfg.map_hw}x{cfg.map_hw})", decoder_rows(dec, slims), [feeds], args.runs, args.creates)

        if args.vision:
            from iga_jax import encoders
            from iga_jax.export.vision import export_vision

            enc = encoders.load_vision("owlvit-random:b32", image_size=args.vision_size)
            vis = tmp / "vision.onnx"
            t = time.perf_counter()
            export_vision(enc, vis)
            print(f"  vision export {time.perf_counter() - t:.0f} s, {vis.stat().st_size / 1e6:.0f} MB", flush=True)
            del enc
            vslims = slim_variants(vis, tmp)
            n = os.cpu_count() or 1
            rows = {
                f"default: opt ALL, {n} threads": (vis, lambda: session(vis, intra=n)),
                "opt BASIC": (vis, lambda: session(vis, level="basic", intra=n)),
                "opt ALL, intra 1": (vis, lambda: session(vis, intra=1)),
                "opt ALL, spinning off": (vis, lambda: session(vis, intra=n, spinning=False)),
            }
            for label, sp in vslims.items():
                rows[f"{label} file, opt ALL"] = (sp, lambda sp=sp: session(sp, intra=n))
            rows["default again (noise check)"] = (vis, lambda: session(vis, intra=n))
            rng = np.random.default_rng(0)
            px = {"pixel_values": rng.normal(0, 1, (1, 3, args.vision_size, args.vision_size)).astype(np.float32)}
            time_rows(f"OWL-ViT B/32 dense-map tower, batch 1, {args.vision_size} px", rows, [px], args.vision_runs, 2)
            # What the controller runs per frame: the tower, then the decoder, back to back, so
            # that the tower's intra-op threads may still spin while the decoder runs.
            pipe = {
                f"default: opt ALL, {n} threads, spinning on": (vis, lambda: (session(vis, intra=n), session(dec, intra=n))),
                "opt ALL, intra 1": (vis, lambda: (session(vis, intra=1), session(dec, intra=1))),
                "opt ALL, spinning off": (vis, lambda: (session(vis, intra=n, spinning=False), session(dec, intra=n, spinning=False))),
                "default again (noise check)": (vis, lambda: (session(vis, intra=n), session(dec, intra=n))),
            }
            time_rows(f"vision ({args.vision_size} px) then decoder, back to back", pipe, [px, dec_feeds], args.vision_runs, 1)


if __name__ == "__main__":
    main()
