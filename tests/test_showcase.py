"""The demo's showcase: the Makefile's `iga control` instruction is a part task the scene allows (the
ground-truth map succeeds on it in the closed-loop smoke scene), and its overlay shows the map and
the jaws on the part."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet")

from iga_jax.closedloop.frame import SHOWCASE, showcase_task, write_frame  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_makefile_runs_the_showcase():
    mk = (ROOT / "Makefile").read_text()
    m = re.search(r"^DEMO_INSTRUCTION\s*\?=\s*(.+)$", mk, re.M)
    assert m and m.group(1).strip() == SHOWCASE
    # The demo frames scene 1 with that instruction, and iga control reads the instruction the frame wrote.
    assert re.search(r"closedloop\.frame \$\(D\)/eval_scenes/scenes/eval-1 \$\(D\)/control --instruction \"\$\(DEMO_INSTRUCTION\)\"", mk)
    assert '--instruction "$$(cat $(D)/control/instruction.txt)"' in mk


@pytest.mark.parametrize("size", [(320, 240), (640, 480)])  # make test's smoke size, and the demo's
def test_showcase_succeeds_with_the_ground_truth_map(size):
    from iga_jax.closedloop.execute import Criteria
    from iga_jax.closedloop.methods import make_method
    from iga_jax.closedloop.run import run_task
    from iga_jax.data.sim import eval_scene

    sc, _, spec = eval_scene(1, tasks=20, width=size[0], height=size[1])
    task = showcase_task(sc, SHOWCASE)
    # A part task: a grasp on the pan's handle, not its body.
    assert task["action"] == "grasp" and task["part"] == "handle" and task["intent"] == "carry_hot"
    assert next(o["category"] for o in sc["objects"] if o["id"] == task["target"]) == "pan"
    m = make_method("affordance-gt", bundle=None, bundle_noaug=None, owl=None)
    rec = run_task(m, sc, spec, task, Criteria(), None)
    assert rec["success"], rec["reason"]
    assert "handle" in rec["metrics"]["first_contact_parts"] and rec["planner"]["primitive"] == "grasp"


def test_frame_writes_the_showcase_and_refuses_what_the_scene_lacks(tmp_path):
    from iga_jax.data.dataset import write_scene
    from iga_jax.data.sim import eval_scene

    sc, images, spec = eval_scene(1, tasks=20, width=160, height=120)
    write_scene(tmp_path / "scenes", sc, images, {"sim.json": spec})
    d = tmp_path / "scenes" / "eval-1"
    info = write_frame(d, tmp_path / "c", instruction=SHOWCASE)
    assert (tmp_path / "c" / "instruction.txt").read_text().strip() == SHOWCASE and info["task"] == showcase_task(sc, SHOWCASE)["id"]
    from iga_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="no object|not a grasp phrasing"):
        write_frame(d, tmp_path / "c", instruction="pick up the mug with hot coffee")  # scene 1 has no mug
    from iga_jax.closedloop.frame import main

    assert main([str(d), str(tmp_path / "c"), "--instruction", "open the kettle"]) != 0
    assert main([str(d), str(tmp_path / "c"), "--instruction", SHOWCASE]) == 0


def _grasp_result(w, h):
    return {"target": {"rotated_box_px": [[40, 30], [120, 30], [120, 90], [40, 90]]}, "instruction": SHOWCASE,
            "action": {"primitive": "grasp"}, "overlay": {"point": [80.0, 60.0], "jaw_dir": [1.0, 0.0], "jaw_len_px": 30.0}}


def test_overlay_shows_the_map_and_the_jaws():
    from iga_jax.deploy import overlay

    h, w = 120, 160
    rgb = np.full((h, w, 3), 200, np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    # A peaked map, like a trained model's softmax: its half-maximum region is a few pixels wide.
    aff = np.exp(-((xx - 80) ** 2 + (yy - 60) ** 2) / (2 * 4.0**2)).astype(np.float32)
    out = overlay.render(rgb, aff, _grasp_result(w, h))
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).astype(int)
    changed = np.abs(out.astype(int) - bgr).max(-1) > 40
    # Legible: well beyond the half-maximum disc (~50 px) the map is coloured, and the peak is turbo's red.
    ring = (np.hypot(xx - 80, yy - 60) > 6) & (np.hypot(xx - 80, yy - 60) < 9) & (np.abs(yy - 60) > 4)
    assert changed[ring].mean() > 0.9
    assert changed.sum() > 300
    # The jaws: cyan plates at both ends of the jaw axis, 15 px either side of the grasp point.
    for u in (65, 95):
        px = out[52:68, u - 1 : u + 2].reshape(-1, 3)
        assert (np.all(np.abs(px.astype(int) - overlay.JAW_BGR) < 40, axis=1)).any()
    # Far from the map the scene stays visible (only a little darker).
    assert np.abs(out[100:110, 5:15].astype(int) - bgr[100:110, 5:15]).max() < 50
    # A refusal keeps its own overlay: the reason in red, the map drawn, the peak ringed.
    ref = overlay.render_refusal(rgb, aff, SHOWCASE, "no grasp closes on the part")
    band = ref[: h // 3]
    assert ((band[..., 2] > 150) & (band[..., 0] < 120)).any()
    assert np.abs(ref.astype(int) - bgr).max(-1)[50:70, 70:90].mean() > 40


def test_overlay_of_an_empty_map_is_the_image():
    from iga_jax.deploy import overlay

    rgb = np.full((60, 80, 3), 120, np.uint8)
    out = overlay._heat(rgb, np.zeros((60, 80), np.float32))
    assert np.array_equal(out, rgb)  # nothing to show: the image as it is
