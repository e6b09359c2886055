"""benchmarks/grounding_by_object.py: which object holds the map's peak, and the per-model tally."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import grounding_by_object as g  # noqa: E402


def _scene(d: Path) -> dict:
    """Two objects on a 40x80 image: a left one (cols 0-39) and a right one (cols 40-79, rows 0-19)."""
    d.mkdir(parents=True)
    left = np.zeros((40, 80), np.uint8)
    left[:, :40] = 255
    right = np.zeros((40, 80), np.uint8)
    right[:20, 40:] = 255
    cv2.imwrite(str(d / "mask_1.png"), left)
    cv2.imwrite(str(d / "mask_2.png"), right)
    return {"objects": [{"id": 1, "model": "mug_classic", "split": "seen", "mask": "mask_1.png"},
                        {"id": 2, "model": "teapot_round", "split": "unseen", "mask": "mask_2.png"}]}


def test_object_at_reads_the_masks_on_the_map_grid(tmp_path):
    sc = _scene(tmp_path / "s")
    masks: dict = {}
    assert g.object_at(sc, tmp_path / "s", (1, 0), (4, 4), masks)["id"] == 1  # left half
    assert g.object_at(sc, tmp_path / "s", (0, 3), (4, 4), masks)["id"] == 2  # top right quarter
    assert g.object_at(sc, tmp_path / "s", (3, 3), (4, 4), masks) is None  # bottom right: the table
    assert len(masks) == 2  # each mask resized once per grid


def test_tally_counts_hits_other_objects_and_the_table():
    rows = [
        {"model": "teapot_round", "split": "unseen", "hit": False, "peak_on": "kettle_squat"},
        {"model": "teapot_round", "split": "unseen", "hit": False, "peak_on": "table"},
        {"model": "teapot_round", "split": "unseen", "hit": True, "peak_on": "target"},
        {"model": "mug_classic", "split": "seen", "hit": True, "peak_on": "target"},
    ]
    t = g.tally(rows)
    assert t["per_model"]["teapot_round"] == {"split": "unseen", "n": 3, "hit": 1, "other_object": 1, "table": 1}
    assert t["split"] == {"seen": [1, 1], "unseen": [1, 3]}
    assert ["teapot_round", "kettle_squat", 1] in t["confusions"] and ["teapot_round", "table", 1] in t["confusions"]
    md = g.markdown("r", t)
    assert "| teapot_round | unseen | 3 | 0.33 | 1 | 1 |" in md and "teapot_round → kettle_squat (1)" in md


def test_scenes_dir_follows_the_manifest_or_the_named_dataset(tmp_path):
    data = tmp_path / "data"
    (data / "scenes").mkdir(parents=True)
    (data / "dataset.json").write_text(json.dumps({"format": "iga-dataset", "scenes_dir": "scenes"}))
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "manifest.json").write_text(json.dumps({"meta": {"data": str(data)}}))
    assert g.scenes_dir(str(cache)) == (cache, data / "scenes")
    (cache / "manifest.json").write_text(json.dumps({"meta": {"data": str(tmp_path / "moved")}}))
    with pytest.raises(SystemExit, match="CACHE@DATASET"):
        g.scenes_dir(str(cache))
    assert g.scenes_dir(f"{cache}@{data}") == (cache, data / "scenes")


@pytest.mark.parametrize("args, msg", [
    (["--run", "a", "--cache", "d=x"], "expected NAME=PATH"),
    (["--run", "a=r", "--run", "a=s", "--cache", "d=x"], "given twice"),
    (["--run", "a=r", "--cache", "d=/nonexistent"], "not a feature cache"),
])
def test_bad_arguments_are_one_line(args, msg):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "grounding_by_object.py"), *args], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode != 0 and msg in r.stderr and "Traceback" not in r.stderr
