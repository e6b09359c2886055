"""The one gripper definition (iga_jax/gripper.py) and its section in the safety file."""

import json

import pytest

from iga_jax.deploy.safety import SafetyConfig, load_safety
from iga_jax.errors import ConfigError
from iga_jax.gripper import Gripper


def test_defaults_are_a_2f85_like_gripper():
    g = Gripper()
    assert g.stroke_m == pytest.approx(0.085)
    assert SafetyConfig().gripper == g


def test_safety_file_sets_the_gripper(tmp_path):
    p = tmp_path / "safety.json"
    p.write_text(json.dumps({"gripper": {"stroke_m": 0.14, "max_payload_kg": 2}}))
    cfg = load_safety(p)
    assert cfg.gripper.stroke_m == pytest.approx(0.14)
    assert cfg.gripper.max_payload_kg == pytest.approx(2.0)
    assert cfg.gripper.finger_width_m == Gripper().finger_width_m  # unset fields keep their defaults
    assert cfg.to_dict()["gripper"]["stroke_m"] == pytest.approx(0.14)


@pytest.mark.parametrize("bad, needle", [
    ({"stroke_m": -0.01}, "gripper.stroke_m: expected a positive number"),
    ({"stroke_m": True}, "gripper.stroke_m"),
    ({"strok_m": 0.1}, "unknown field(s) ['strok_m']"),
    ([0.085], "expected a JSON object"),
])
def test_bad_gripper_sections_name_the_field(tmp_path, bad, needle):
    p = tmp_path / "safety.json"
    p.write_text(json.dumps({"gripper": bad}))
    with pytest.raises(ConfigError) as e:
        load_safety(p)
    assert needle in str(e.value) and str(p) in str(e.value)


def test_shipped_default_safety_file_matches_the_defaults():
    from pathlib import Path

    cfg = load_safety(Path(__file__).resolve().parents[1] / "deploy" / "default_safety.json")
    assert cfg.gripper == Gripper()
