"""benchmarks/robot_scoreboard.py: the per-draw tallies and the target checks it prints, on
hand-built results (the closed loop itself is covered by the closed-loop tests)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "robot_scoreboard.py"


def _module():
    spec = importlib.util.spec_from_file_location("robot_scoreboard", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(sensor, method, outcomes):
    """outcomes: (action, part, success) triples."""
    return [{"sensor": sensor, "method": method, "action": a, "part": p, "success": s, "reason": "ok" if s else "dropped"}
            for a, p, s in outcomes]


def _results():
    # affordance-gt, ideal: 9/10, grasps 5/6, non-body 7/8; box: non-body 2/8 -> gap 62.5 pts.
    aff = [("grasp", "handle", True)] * 5 + [("grasp", "handle", False)] + [("push", "rim", True)] * 2 + [("push", "body", True)] * 2
    box = [("grasp", "handle", False)] * 6 + [("push", "rim", True)] * 2 + [("push", "body", True)] * 2
    # d435: affordance-gt 8/10 (below 85%); iganet 7/10 ideal -> 6/10 d435 (loses 10 pts).
    aff_d = aff[:4] + [("grasp", "handle", False)] * 2 + aff[6:]
    ig = [("grasp", "handle", True)] * 4 + [("grasp", "handle", False)] * 2 + [("push", "rim", True)] * 3 + [("push", "body", False)]
    ig_d = ig[:3] + [("grasp", "handle", False)] + ig[4:]
    results = (_rows("ideal", "affordance-gt", aff) + _rows("ideal", "box-center-gt", box) + _rows("ideal", "iganet", ig)
               + _rows("d435", "affordance-gt", aff_d) + _rows("d435", "box-center-gt", box) + _rows("d435", "iganet", ig_d))
    res = {"sensors": ["ideal", "d435"], "methods": ["iganet", "box-center-gt", "affordance-gt"], "results": results}
    jobs = [{"sensor": "ideal", "wall_s": 10.0}, {"sensor": "d435", "wall_s": 20.0}]
    return res, jobs


def test_summary_and_checks():
    m = _module()
    res, jobs = _results()
    s = m.summarise(res, jobs, workers=2)
    assert s["ideal"]["methods"]["affordance-gt"]["all"] == (9, 10)
    assert s["ideal"]["methods"]["affordance-gt"]["grasp"] == (5, 6)
    assert s["ideal"]["methods"]["box-center-gt"]["non_body"] == (2, 8)
    assert s["ideal"]["tasks_per_s"] == 30 / (10.0 / 2) and s["d435"]["tasks_per_s"] == 30 / (20.0 / 2)
    got = {name: (ok, fig) for name, ok, fig in m.checks(s)}
    assert got["ceiling >= 90% (ideal)"][0] and not got["ceiling grasps >= 85% (ideal)"][0]  # 5/6 = 83.3%
    assert got["non-body gap >= 25 pts (ideal)"] == (True, "+62.5 pts")
    assert not got["ceiling >= 85% (d435)"][0]  # 8/10
    assert got["IGANet loses <= 5 pts (d435)"] == (False, "+10.0 pts")
    assert got[">= 2 tasks/s (ideal)"][0] and got[">= 2 tasks/s (d435)"][0]
    md = m.table("report draw 5", s)
    assert md.startswith("### report draw 5\n")
    assert "| ideal | affordance-gt | 9/10 (90.0%) | 5/6 (83.3%) | 7/8 (87.5%) | 0 |" in md


def test_bad_bundle_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), "--bundle", str(tmp_path), "--out", str(tmp_path / "o"),
                        "--commit", "0123456789abcdef0123456789abcdef01234567"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "model_card.json" in r.stderr and "Traceback" not in r.stderr
