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


def add_controller(p: argparse.ArgumentParser, *, grasp_note: str = "") -> None:
    """What a controller is built from, alike for `iga control` and `iga serve`: the bundle, the
    fixed camera, the safety file, the grasp rule and the onnxruntime session options."""
    add_bundle(p)
    p.add_argument("--camera", default=None,
                   help="CAM.json of the fixed camera: intrinsics, depth_scale, T_base_camera or an extrinsics file (needed for 3-D actions)")
    p.add_argument("--safety", default=None,
                   help="safety JSON: workspace bounds, max depth, offsets, the gripper, limits (see deploy/default_safety.json)")
    add_grasp_rule(p, note=grasp_note)
    add_session(p)


def add_session(p: argparse.ArgumentParser) -> None:
    """onnxruntime session options (iga_jax.deploy.runtime.SessionSettings; defaults measured in docs/history/2026-12-14-export-inference-onnx.md)."""
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    p.add_argument("--ort-opt-level", default="all", choices=["disable", "basic", "extended", "all"],
                   help="onnxruntime graph optimisation level (default all: the fastest measured)")
    p.add_argument("--ort-spinning", default="on", choices=["on", "off"],
                   help="let idle onnxruntime threads busy-wait between kernels (default on: fastest on idle cores; "
                   "off was faster when other processes kept the cores busy, and leaves them more CPU)")


def session_settings(args: argparse.Namespace):
    """The SessionSettings that add_session's flags name (runtime is imported only here: --help stays light)."""
    from iga_jax.deploy.runtime import SessionSettings

    return SessionSettings(threads=args.threads, opt_level=args.ort_opt_level, spinning=args.ort_spinning == "on")
