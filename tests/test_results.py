"""The controller's typed results: the action record builders, the result's map, the scene parser."""

from __future__ import annotations

import json

import numpy as np
import pytest

from iga_jax.deploy import controller, inputs
from iga_jax.deploy.planner import SceneSummary, rules_plan
from iga_jax.errors import ImageError, SafetyRefusal


def test_records_carry_the_one_format_and_version():
    r = controller.refusal_record(SafetyRefusal("outside the workspace"), instruction="x")
    assert r == {"format": controller.ACTION_FORMAT, "version": controller.ACTION_VERSION, "refused": True,
                 "reason": "outside the workspace", "exit_code": SafetyRefusal.exit_code, "action": None, "instruction": "x"}
    res = controller.ControlResult(controller.action_record(mode="2d"), np.zeros((2, 3), np.float32))
    assert res["mode"] == "2d" and dict(res) == res.record and res.affordance.shape == (2, 3)
    json.dumps(res.record)  # the record alone is what action.json holds


def test_direction_words_mark_the_end_point_relative():
    scene = SceneSummary(["mug"], [(10, 10, 30, 30)], (64, 48))
    assert rules_plan("push the mug to the left", scene, (20.0, 20.0), 10.0).end_relative
    assert not rules_plan("pick up the mug", scene, (20.0, 20.0), 10.0).end_relative


def test_a_scene_parses_from_a_document_as_from_its_file(tmp_path):
    doc = {"objects": [{"category": "mug", "box": [2, 3, 10, 12]}, {"category": "cup", "box": [0, 0, 8, 8], "polygon": [[1, 1], [6, 1], [4, 6]]}]}
    (tmp_path / "scene.json").write_text(json.dumps(doc))
    a = inputs.load_scene(tmp_path / "scene.json", (16, 16))
    b = inputs.parse_scene(doc, (16, 16), "request: scene")
    assert [(o.category, o.box) for o in a] == [(o.category, o.box) for o in b]
    assert all(np.array_equal(x.mask, y.mask) for x, y in zip(a, b, strict=True))
    # Over HTTP a mask file would name a file on the server: refused with the field named.
    with pytest.raises(ImageError, match=r"request: scene: objects\[0\]: mask: a mask file is not accepted"):
        inputs.parse_scene({"objects": [{"category": "mug", "box": [2, 3, 10, 12], "mask": "../../etc/m.png"}]}, (16, 16), "request: scene")
