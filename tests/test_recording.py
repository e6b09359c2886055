"""`--rerun FILE.rrd` (deploy/recording.py, closedloop/recording.py): recordings read back with rerun's
own reader hold each task's entities at its timestamps, agree with action.json / results.json, and
rerun is never imported without the flag."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.bundles import H, W, scene_files
from tests.conftest import ROOT, iga

pytest.importorskip("rerun")

GRASP = "pick up the handle of object 0 (v0)"  # in the synthetic cache's instruction table

# `iga` in-process, reporting whether any rerun module was imported (the CLI's own subprocess would hide it).
RUNNER = """
import json, sys
from iga_jax.cli import main
rc = main(sys.argv[1:])
print(json.dumps({"rc": rc, "rerun": sorted(m for m in sys.modules if m.split(".")[0] in ("rerun", "rerun_bindings"))}))
"""


def run_iga(*args, timeout=600):
    r = subprocess.run([sys.executable, "-c", RUNNER, *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1]), r


def rows(path):
    from iga_jax.deploy.recording import read_rows

    return read_rows(path)


def data_rows(rec, entity):
    """The entity's rows that hold data (not the Clear of the next task)."""
    return [r for r in rec.get(entity, []) if "Clear:is_recursive" not in r]


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    return scene_files(tmp_path_factory.mktemp("frame"))


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """A wide gripper (tests/test_control.py `wide`): the frame's blocks are 14 cm across."""
    p = tmp_path_factory.mktemp("safety") / "wide.json"
    p.write_text(json.dumps({"gripper": {"stroke_m": 0.3}, "max_target_area_m2": 1.0}))
    return str(p)


def control_args(bundle, frame, out, *extra):
    return ["control", "--bundle", str(bundle), "--rgb", frame["rgb"], "--depth", frame["depth"], "--camera", frame["camera"],
            "--scene", frame["scene"], "--instruction", GRASP, "--out", str(out), *extra]


def test_control_recording_holds_the_frame_the_cloud_and_the_jaws(table_bundle, frame, wide, tmp_path):
    rrd = tmp_path / "step.rrd"
    report, _ = run_iga(*control_args(table_bundle, frame, tmp_path / "a.json", "--grasp-rule", "paper", "--safety", wide, "--rerun", str(rrd)))
    assert report["rc"] == 0 and report["rerun"]  # imported: the flag was given
    act = json.loads((tmp_path / "a.json").read_text())["action"]
    rec = rows(rrd)
    for entity in ("/world/camera/image/rgb", "/world/camera/image/affordance", "/world/camera/image", "/world/camera", "/world/points",
                   "/world/affordance", "/world/action/grasp/jaws", "/world/action/grasp/tcp", "/world/camera/image/action", "/task/summary"):
        got = data_rows(rec, entity)
        assert [(r["task"], r["t"]) for r in got] == [(0, 0.0)], entity
    assert rec["/world"][0]["task"] is None  # the base frame's axes: static
    assert bytes(data_rows(rec, "/world/camera/image/rgb")[0]["EncodedImage:blob"][0][:2]) == b"\xff\xd8"  # a JPEG, not raw pixels
    # The cloud is the depth in the base frame: a flat 0.70 m under a camera 0.75 m up is the plane z = 0.05,
    # every 4th pixel each way less the frame's holes.
    pts = np.asarray(data_rows(rec, "/world/points")[0]["Points3D:positions"])
    assert pts.shape[1] == 3 and 0.8 * (W // 4) * (H // 4) <= len(pts) <= (W // 4) * (H // 4)
    np.testing.assert_allclose(pts[:, 2], 0.05, atol=1e-5)
    # The jaws are the gripper's pads at the planned opening (the wide file's 300 mm stroke, 12 mm pads),
    # across the grasp's angle, standing on the tool point.
    jaws = data_rows(rec, "/world/action/grasp/jaws")[0]
    c = np.asarray(jaws["Boxes3D:centers"])
    gap = c[1] - c[0]
    assert np.linalg.norm(gap) == pytest.approx(act["opening_m"] + 0.012, abs=1e-5)
    assert np.degrees(np.arctan2(gap[1], gap[0])) % 180 == pytest.approx(act["angle_deg"] % 180, abs=1e-3)
    np.testing.assert_allclose(c.mean(0), np.add(act["position"], [0, 0, 0.03]), atol=1e-5)
    assert np.asarray(jaws["Boxes3D:half_sizes"])[0] == pytest.approx([0.006, 0.01, 0.03])
    assert GRASP in data_rows(rec, "/task/summary")[0]["TextDocument:text"][0]


def test_control_recording_of_a_refusal_says_why(table_bundle, frame, tmp_path):
    """The map rule refuses the flat frame (exit 3): the recording holds what the model saw and the reason."""
    rrd = tmp_path / "refused.rrd"
    r = iga(*control_args(table_bundle, frame, tmp_path / "a.json", "--rerun", str(rrd)))
    assert r.returncode == 3, r.stderr
    rec = rows(rrd)
    text = data_rows(rec, "/task/summary")[0]["TextDocument:text"][0]
    assert "refused" in text and "rises above the fingertips" in text
    assert data_rows(rec, "/world/camera/image/affordance") and data_rows(rec, "/world/points")
    assert not data_rows(rec, "/world/action/grasp/jaws")  # nothing was planned


def test_control_without_the_flag_never_imports_rerun(table_bundle, frame, wide, tmp_path):
    report, _ = run_iga(*control_args(table_bundle, frame, tmp_path / "a.json", "--grasp-rule", "paper", "--safety", wide))
    assert report["rc"] == 0 and report["rerun"] == []
    # Nor does importing the robot side and the closed loop.
    r = subprocess.run([sys.executable, "-c", "import sys, iga_jax.deploy.cli, iga_jax.deploy.recording, iga_jax.closedloop.cli, "
                        "iga_jax.closedloop.run, iga_jax.closedloop.recording; print([m for m in sys.modules if m.startswith('rerun')])"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr


@pytest.mark.parametrize(("name", "needle"), [("x.txt", "expected a .rrd file name"), ("nodir/x.rrd", "does not exist")])
def test_bad_recording_path_is_one_line(table_bundle, frame, tmp_path, name, needle):
    r = iga(*control_args(table_bundle, frame, tmp_path / "a.json", "--rerun", str(tmp_path / name)))
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "a.json").exists()  # refused before any work


def test_jaw_boxes_stand_on_the_tool_point():
    from iga_jax.deploy.recording import jaw_boxes
    from iga_jax.gripper import Gripper

    g = Gripper()
    centres, halves, quats = jaw_boxes({"position": [0.4, -0.1, 0.02], "angle_deg": 90.0, "opening_m": 0.05}, g)
    # Jaw axis along base y: the inner faces 50 mm apart, the pads from the tool point up.
    np.testing.assert_allclose(centres, [[0.4, -0.1 - 0.031, 0.05], [0.4, -0.1 + 0.031, 0.05]], atol=1e-12)
    np.testing.assert_allclose(centres[1, 1] - halves[1, 0] - (centres[0, 1] + halves[0, 0]), 0.05, atol=1e-12)
    np.testing.assert_allclose(quats[0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])


# --- iga eval sim ----------------------------------------------------------------------------------------------


def _sim(report, *extra):
    return run_iga("eval", "sim", "--scenes", "1", "--tasks", "2", "--size", "320x240", "--methods", "affordance-gt,box-center-gt",
                   "--report", str(report), *extra)


def test_eval_sim_recording_with_two_workers_holds_every_task(tmp_path):
    pytest.importorskip("pybullet")
    rrd, rep = tmp_path / "sim.rrd", tmp_path / "rep"
    report, r = _sim(rep, "--workers", "2", "--rerun", str(rrd))
    assert report["rc"] == 0
    assert "recording" in r.stdout and "(4 tasks)" in r.stdout
    assert not (tmp_path / "sim.rrd.parts").exists() and not list(tmp_path.glob(".sim.rrd*"))  # parts merged and removed
    import rerun.chunk as rc

    from iga_jax.deploy.recording import TASK_SLOT_S

    reader = rc.RrdReader(str(rrd))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1  # the workers' parts merged, one layout
    res = json.loads((rep / "results.json").read_text())["results"]
    rec = rows(rrd)
    # Task numbers: jobs in --methods x --scenes order, then each job's tasks (results.json's order).
    for n, t in enumerate(res):
        for entity in ("/world/camera/image/rgb", "/world/camera", "/world/points", "/world/objects/before", "/world/objects/after", "/task/verdict"):
            assert n in {row["task"] for row in data_rows(rec, entity)}, (n, entity)
        summary = next(row for row in data_rows(rec, "/task/summary") if row["task"] == n)["TextDocument:text"][0]
        assert f"{t['method']}, scene 1, task {t['task_id']}" in summary and t["instruction"] in summary
        verdict = next(row for row in data_rows(rec, "/task/verdict") if row["task"] == n)
        assert verdict["TextDocument:text"][0].startswith(f"**{'success' if t['success'] else 'failure'}**: {t['reason']}")
        start = next(row for row in data_rows(rec, "/world/camera/image/rgb") if row["task"] == n)
        assert start["sim_time"] == n * TASK_SLOT_S and start["t"] == 0.0
        motion = [row for row in data_rows(rec, "/world/executed/gripper") if row["task"] == n]
        if t["executed"] is None:  # refused or the wrong primitive: nothing moved
            assert not motion
            assert "refused" in summary or t["reason"].startswith("planner chose")
            continue
        # The executed motion: the palm and two fingers, sampled on the sim clock within the task's slot.
        ts = [row["t"] for row in motion]
        assert len(ts) > 10 and ts == sorted(ts) and 0 < ts[0] < ts[-1] < TASK_SLOT_S
        assert all(len(row["Boxes3D:centers"]) == 3 for row in motion)
        assert verdict["t"] >= ts[-1]
        kind = "grasp" if t["action"] == "grasp" else "push"
        assert n in {row["task"] for row in data_rows(rec, f"/world/action/{kind}/" + ("jaws" if kind == "grasp" else "path"))}
        # The objects moved as the judge saw: a successful push moved its target >= 6 cm between before and after.
        if kind == "push" and t["success"]:
            before = next(row for row in data_rows(rec, "/world/objects/before") if row["task"] == n)
            after = next(row for row in data_rows(rec, "/world/objects/after") if row["task"] == n)
            i = [f"#{t['target']} (" in lab for lab in before["Arrows3D:labels"]].index(True)
            assert after["Arrows3D:labels"][i].endswith(f"#{t['target']} (after)")
            assert np.linalg.norm(np.subtract(after["Arrows3D:origins"][i], before["Arrows3D:origins"][i])[:2]) >= 0.06
    # A rerun resumes every job: no task runs, so none is recorded, and it says so.
    report, r = _sim(rep, "--workers", "2", "--rerun", str(rrd))
    assert report["rc"] == 0 and "4 resumed tasks are not in it" in r.stdout
    assert not any(data_rows(rows(rrd), e) for e in ("/world/points", "/task/verdict"))


def test_eval_sim_without_the_flag_never_imports_rerun(tmp_path):
    pytest.importorskip("pybullet")
    report, _ = run_iga("eval", "sim", "--scenes", "1", "--tasks", "1", "--size", "320x240", "--methods", "box-center-gt", "--workers", "1",
                        "--report", str(tmp_path / "rep"))
    assert report["rc"] == 0 and report["rerun"] == []


def test_missing_viz_extra_is_one_line_before_any_work(tmp_path):
    """Without rerun-sdk (here: a `rerun` that fails to import, ahead on the path) --rerun names the extra."""
    fake = tmp_path / "site"
    (fake / "rerun").mkdir(parents=True)
    (fake / "rerun" / "__init__.py").write_text("raise ImportError('no rerun here')\n")
    env = {"PYTHONPATH": f"{fake}:{ROOT}"}
    rep = tmp_path / "rep"
    r = iga("eval", "sim", "--scenes", "1", "--tasks", "1", "--methods", "box-center-gt", "--report", str(rep),
            "--rerun", str(tmp_path / "x.rrd"), env=env)
    assert r.returncode == 2 and "pip install 'iga-jax[viz]'" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not rep.exists()
