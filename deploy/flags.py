"""Flags that `iga control`, `iga serve` and `iga eval sim` share, defined once (argparse only:
imported by `--help`, so nothing heavy here). The grasp rules themselves are deploy/controller.py's."""

from __future__ import annotations

import argparse

# How a 3-D grasp is placed (deploy/controller.py `control(grasp_rule=...)`):
#   paper  the paper's rule: at the map's peak, jaws across the short side of the target's rotated
#          box, z = h - grasp_z_offset_m, the gripper opened to its full stroke
#   map    geometry.grasp_3d_map: the peak's local width on a height map, the opening it needs
#          (refused above the stroke), both fingers' landing spots clear, z from the part's local top
GRASP_RULES = ("map", "paper")
DEFAULT_GRASP_RULE = "map"  # what `iga control` and `iga eval sim` use (measured better: docs/BENCHMARKS.md)
GRASP_RULE_HELP = (
    "how a 3-D grasp is placed (recorded in action.json as grasp_rule): map (default: the map's best point, the jaw "
    "axis across the part's local width on a height map from the depth, the opening that width needs plus a margin, "
    "refused when wider than the safety file's gripper stroke or when a finger would land on a taller neighbour; z from "
    "the part's local top) or paper (the paper's rule: the short side of the target's rotated box, z = h - "
    "grasp_z_offset_m, the gripper fully open). 2-D actions always use the rotated box"
)


def add_grasp_rule(p: argparse.ArgumentParser, *, default: str | None = DEFAULT_GRASP_RULE, note: str = "") -> None:
    p.add_argument("--grasp-rule", default=default, choices=list(GRASP_RULES), help=GRASP_RULE_HELP + note)


def add_bundle(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", required=True, help="bundle directory from 'iga export' (its hashes and shapes are checked)")
