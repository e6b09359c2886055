"""The CPU a --rerun recording adds to each closed-loop task, measured inside one process.

    PYTHONPATH=$PWD python benchmarks/rerun_task_cost.py

Runs 10 affordance-gt tasks (scenes 1 and 4, 5 tasks each, 640x480) through closedloop.run.run_task
with a recording, and times (time.process_time: every thread of the process, rerun's encoder
threads included) the recording's hooks (TaskRecording.planned / on_step / finished) against the
whole task. Other processes on the machine do not enter a process's own CPU time, so this holds on a
loaded machine where wall-time ratios (benchmarks/rerun_overhead.py) drown in the noise.
"""

import json
import tempfile
import time
from pathlib import Path

from iga_jax.closedloop import recording as R
from iga_jax.closedloop.execute import Criteria
from iga_jax.closedloop.methods import make_method
from iga_jax.closedloop.run import EvalSpec, load_scenes, run_task, task_order
from iga_jax.gripper import Gripper


def main() -> None:
    spent = {"cpu": 0.0}

    def timed(f):
        def g(*a, **k):
            t = time.process_time()
            out = f(*a, **k)
            spent["cpu"] += time.process_time() - t
            return out

        return g

    # Wrapping the hooks (not the library) measures exactly what --rerun adds to a task.
    for name in ("planned", "on_step", "finished"):
        setattr(R.TaskRecording, name, timed(getattr(R.TaskRecording, name)))
    spec = EvalSpec(["affordance-gt"], [1, 4], 5, 0, 1, Path(tempfile.mkdtemp()), {}, {}, None)
    scenes = load_scenes(spec)
    method = make_method("affordance-gt", bundle=None, bundle_noaug=None, owl=None, grasp_rule="map", gripper=Gripper().to_dict(), threads=1)
    t = time.process_time()
    part = R.PartRecorder({"part": str(Path(tempfile.mkdtemp()) / "cost.rrd"), "recording_id": "cost", "first_task": 0}, Gripper())
    t_open = time.process_time() - t
    total, n = 0.0, 0
    for k in (1, 4):
        sc, sim = scenes[k]
        tasks = {t["id"]: t for t in sc["tasks"]}
        for tid in task_order(sc, 5):
            t = time.process_time()
            run_task(method, sc, sim, tasks[tid], Criteria(), None, part.task(n, f"scene {k} {tid}", sc))
            total += time.process_time() - t
            n += 1
    t = time.process_time()
    part.close()
    t_close = time.process_time() - t
    print(json.dumps({"tasks": n, "task_cpu_s_mean": round(total / n, 4), "recording_cpu_s_mean": round(spent["cpu"] / n, 4),
                      "share_of_task_without": round(spent["cpu"] / (total - spent["cpu"]), 4), "open_cpu_s": round(t_open, 3),
                      "close_cpu_s": round(t_close, 3)}))


if __name__ == "__main__":
    main()
