"""The two-finger gripper, defined once: the grasp rule, the safety layer and the simulator read it.

    g = Gripper()                           # an 85 mm stroke, like common 2-finger grippers
    g = Gripper.from_dict({"stroke_m": 0.14}, where="safety.json gripper")

The safety file's `gripper` section (deploy/default_safety.json) is parsed by `from_dict`, so a
real robot's gripper is described in one place and every stage agrees on what it can close on.
numpy-free and dependency-free: deploy/ imports it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from iga_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Gripper:
    stroke_m: float = 0.085  # widest opening between the finger pads (Robotiq 2F-85: 85 mm)
    finger_width_m: float = 0.02  # pad size along the closing face, across the jaw axis
    finger_thickness_m: float = 0.012  # pad size along the jaw axis (what must fit beside the part)
    finger_length_m: float = 0.06  # how far the pads reach below the palm
    max_payload_kg: float = 5.0  # the rated payload (Robotiq 2F-85: 5 kg)

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: Any, where: str = "gripper") -> Gripper:
        """A gripper from a JSON object; every field optional, each a positive finite number."""
        return cls(**positive_fields(cls, raw, where))


def positive_fields(cls: type, raw: Any, where: str) -> dict[str, float]:
    """The keyword arguments of dataclass `cls` from a JSON object whose fields are all optional
    positive finite numbers (the safety file's `gripper` and `descent` sections), or a one-line
    ConfigError naming `where` and the field."""
    names = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a JSON object with some of {sorted(names)}, found {raw!r}")
    unknown = set(raw) - names
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)} (known: {sorted(names)})")
    kw = {}
    for name, value in raw.items():
        if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"{where}.{name}: expected a positive number, found {value!r}")
        kw[name] = float(value)
    return kw
