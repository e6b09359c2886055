"""Scene generator throughput and dataset size (docs/PERFORMANCE.md, "Data and encoders").

    .venv/bin/python benchmarks/synth_throughput.py [--scenes 40] [--repeats 3] [--default-set 300]

Measures, at 640x480 RGB-D + segmentation on this machine:
  - scenes/s with 1 and 2 worker processes, side by side in one run (median of --repeats runs,
    each into a fresh folder; process start-up included, as a user sees it),
  - the time of one TinyRenderer call on a built scene (median of 20),
  - bytes per scene, split by file kind,
  - the size and wall time of the default training set that `make demo` writes (--default-set scenes).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from _timing import load_average, machine  # this script's folder is on sys.path


def _bytes_by_kind(root: Path) -> dict[str, float]:
    kinds: dict[str, int] = {}
    scenes = [d for d in (root / "scenes").iterdir() if d.is_dir()]
    for d in scenes:
        for f in d.iterdir():
            k = f.name.split("_")[0].split(".")[0] if not f.name.startswith("mask_") else ("part mask" if f.name.count("_") >= 2 else "object mask")
            kinds[k] = kinds.get(k, 0) + f.stat().st_size
    return {k: v / len(scenes) for k, v in sorted(kinds.items())}


def _cpu() -> float:
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--default-set", type=int, default=300, help="scenes in the default training set (Makefile DEMO_SCENES)")
    args = ap.parse_args()

    from iga_jax.data.dataset import Dataset
    from iga_jax.data.sim import scene, synth

    tmp = Path(tempfile.mkdtemp(prefix="iga-synth-bench-"))
    res: dict = {"size": "640x480", "scenes": args.scenes, "load_average_at_start": load_average(), "machine": machine()}
    try:
        for workers in (1, 2):
            rates, cpu = [], []
            for r in range(args.repeats):
                out = tmp / f"w{workers}-{r}"
                t = time.perf_counter()
                c0 = _cpu()
                synth.synthesize(out, scenes=args.scenes, seed=r, workers=workers, width=640, height=480)
                rates.append(args.scenes / (time.perf_counter() - t))
                cpu.append((_cpu() - c0) / args.scenes)
                if r < args.repeats - 1 or workers == 1:
                    shutil.rmtree(out)
            # CPU seconds per scene (this process and its reaped workers) is what the shared
            # machine's load does not distort much; 2 / cpu_s is the rate on 2 idle cores.
            res[f"cpu_s_per_scene_{workers}w"] = statistics.median(cpu)
            res[f"scenes_per_s_{workers}w"] = statistics.median(rates)
            res[f"scenes_per_s_{workers}w_all"] = rates
        keep = tmp / f"w2-{args.repeats - 1}"
        per_kind = _bytes_by_kind(keep)
        res["bytes_per_scene"] = sum(per_kind.values())
        res["bytes_per_scene_by_kind"] = per_kind
        info = Dataset(keep).info()
        res["tasks_per_scene"] = info["tasks"] / args.scenes
        # one render call on a built scene
        sc = next(Dataset(keep).scenes())
        live = scene.reload_scene(sc.sim_path)
        times = []
        for _ in range(20):
            t = time.perf_counter()
            live.render()
            times.append(time.perf_counter() - t)
        live.close()
        res["render_ms_median"] = 1000 * statistics.median(times)
        if args.default_set:
            out = tmp / "default"
            t = time.perf_counter()
            synth.synthesize(out, scenes=args.default_set, seed=0, workers=2, width=640, height=480)
            res["default_set_seconds"] = time.perf_counter() - t
            res["default_set_bytes"] = int(sum(f.stat().st_size for f in out.rglob("*") if f.is_file()))
            info = Dataset(out).info()
            res["default_set_tasks"] = info["tasks"]
            res["default_set_splits"] = info["scenes"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(res, indent=2, default=float))
    print()
    print(f"load average at start: {res['load_average_at_start']}")
    print(f"| scenes/s, 1 worker | {res['scenes_per_s_1w']:.1f} |")
    print(f"| scenes/s, 2 workers | {res['scenes_per_s_2w']:.1f} (x{res['scenes_per_s_2w'] / res['scenes_per_s_1w']:.2f}) |")
    print(f"| CPU s per scene, 1 / 2 workers | {res['cpu_s_per_scene_1w']:.3f} / {res['cpu_s_per_scene_2w']:.3f} (2 idle cores: ~{2 / res['cpu_s_per_scene_2w']:.1f} scenes/s) |")
    print(f"| one render call (RGB-D + seg) | {res['render_ms_median']:.0f} ms |")
    print(f"| bytes per scene | {res['bytes_per_scene'] / 1e3:.0f} kB ({', '.join(f'{k} {v / 1e3:.0f} kB' for k, v in res['bytes_per_scene_by_kind'].items())}) |")
    print(f"| tasks per scene | {res['tasks_per_scene']:.1f} |")
    if args.default_set:
        print(f"| default training set ({args.default_set} scenes, 2 workers) | {res['default_set_seconds']:.0f} s, {res['default_set_bytes'] / 1e6:.0f} MB, {res['default_set_tasks']} tasks {res['default_set_splits']} |")


if __name__ == "__main__":
    main()
