"""The approach as a guarded move: one definition that the controller writes into every 3-D action
and that the simulated executor and the UR5 adapter both carry out.

A plain moveL to a height computed from depth drives the fingers into the table as soon as the
depth or the hand-eye calibration is a few millimetres off (a real RGB-D camera's are: docs/EVAL.md
"Sensing"). So the last part of every approach is guarded:

    fast moveL to `from_z` (start_above_m above the planned fingertip height), then
    descend at `speed_mps` until the fingers feel `force_n`, or until `until_z`, then
    after a touch-down the tool backs off `back_off_m` (the plan's clearance) above the touch and the
    rest of the path shifts by the touch's offset: a grasp closes there, a push runs its line there;
    a grasp that meets something before its planned height closes where it stopped.

`until_z` is the planned height, except where the plan puts the fingers onto a surface (a flat
part picked with the fingertips on the table; every push, which runs just above the table): there
the move goes on until it touches, at most `margin_m` below the surface it expects, so a surface
seen too high is still found and a surface seen too low is not driven into.

numpy-free: deploy/ and the simulator import it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from iga_jax.gripper import positive_fields

# A grasp whose fingertips are planned within this of the table is a touch-down grasp (the map rule
# puts them GRASP_TABLE_CLEARANCE_M = 0.5 mm above it for a flat part; 1 mm of float slack on top).
TOUCH_WITHIN_M = 0.0015


@dataclasses.dataclass(frozen=True)
class Descent:
    """The guarded descent's limits: the safety file's `descent` section (every field optional)."""

    speed_mps: float = 0.05  # descent speed once guarded (UR guarded approaches: 0.01-0.05 m/s)
    force_n: float = 15.0  # contact force that ends the descent (well under the 40 N squeeze)
    margin_m: float = 0.01  # how far below the expected surface a touch-down may go looking for it
    start_above_m: float = 0.02  # the guarded part starts this far above the planned fingertip height

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: Any, where: str = "descent") -> Descent:
        return cls(**positive_fields(cls, raw, where))


def guarded_descent(action: dict[str, Any], descent: Descent) -> dict[str, Any]:
    """The `guarded` record of a 3-D grasp or push (see the module docstring); heights in base metres."""
    if action["primitive"] == "grasp":
        target = float(action["position"][2])
        ground = action.get("ground_height_m")  # the map rule measures the table; the paper rule does not
        touch = ground is not None and target - float(ground) <= TOUCH_WITHIN_M
        surface = float(ground) if ground is not None else None
        # Touched down, the pads rest on the table with the stop force on them and their friction
        # holds them open: rise to the planned clearance above the touch before closing (measured:
        # closing while pressed, the fingers never reached a flat handle between them).
        back_off = max(0.0, target - surface) if touch else 0.0
    else:
        target = float(action["start"][2])
        ground = action.get("ground_height_m")
        surface = float(ground) if ground is not None else target
        touch = True  # the push height is found by touching the table, then backing off to the plan's clearance
        back_off = max(0.0, target - surface)
    until = surface - descent.margin_m if touch else target
    return {
        "from_z": round(target + descent.start_above_m, 6),
        "target_z": round(target, 6),
        "surface_z": None if surface is None else round(surface, 6),
        "until_z": round(until, 6),
        "touch": touch,
        "back_off_m": round(back_off, 6),
        "speed_mps": descent.speed_mps,
        "force_n": descent.force_n,
    }
