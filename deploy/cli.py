"""iga control --bundle B --rgb IMG [--depth IMG --camera CAM.json] --instruction "..." [--scene SCENE.json]
[--planner rules|llm:<model>] [--grasp-rule map|paper] --out action.json [--overlay out.png] [--rerun rec.rrd] [--timing]

Imports only numpy, onnxruntime, OpenCV and tokenizers (and iga_jax's numpy-only modules).
Exit codes: 0 ok, 3 refused for safety (action.json says why), 8 bad bundle, 10 bad image,
11 bad depth, 12 bad instruction, 13 bad camera, 14 planner, 2 bad flags.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

from iga_jax.deploy import flags


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run an exported bundle on one RGB(-D) image and write the grasp or push to action.json. "
        "With --depth and --camera the action is in the robot base frame (metres); without them it "
        "is in image pixels and marked 2-D. Exit codes: 3 safety refusal, 8 bundle, 10 image, "
        "11 depth, 12 instruction, 13 camera, 14 planner, 15 robot."
    )
    flags.add_controller(p)
    p.add_argument("--rgb", required=True, help="colour image (PNG/JPEG, 8-bit, 3 channels) or .npy uint8 [H,W,3] RGB")
    p.add_argument("--depth", default=None, help="depth aligned to --rgb: 16-bit PNG (x depth_scale) or .npy float metres")
    p.add_argument("--instruction", required=True, help="the command, e.g. \"pick up the mug by its handle\"")
    p.add_argument("--scene", default=None, help="SCENE.json: detections (category, box, mask or polygon) from an external detector")
    p.add_argument("--planner", default="rules", help="rules (offline intent grammar) or llm:<model> (OpenAI-compatible; "
                   "OPENAI_BASE_URL, OPENAI_API_KEY); falls back to rules on failure")
    p.add_argument("--llm-timeout", type=float, default=30.0, help="seconds per LLM request")
    p.add_argument("--llm-retries", type=int, default=2, help="extra LLM attempts after a failure before falling back")
    p.add_argument("--llm-cache", default=None, help="directory of cached LLM replies (default $IGA_LLM_CACHE or ~/.cache/iga/llm)")
    p.add_argument("--out", required=True, help="action.json to write (also written, with the reason, when refused)")
    p.add_argument("--overlay", default=None, help="PNG: affordance heatmap over the RGB with the grasp or push drawn (refused: the heatmap, its peak and the reason)")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="write a 3-D recording for the Rerun viewer: the RGB, the depth as points in the base frame, the affordance map, "
                        "the grasp with the gripper's jaws at the planned opening or the push path, or the refusal reason "
                        "(needs rerun-sdk: pip install 'iga-jax[viz]'; docs/EVAL.md 'Recordings')")
    p.add_argument("--timing", action="store_true", help="print per-stage latency (ms) to stderr")
    p.add_argument("--robot", default=None, choices=["ur5"],
                   help="execute the action on a robot adapter: moveL moves, the approach as the action's guarded descent "
                        "(stopped on contact), the gripper through the --safety file's robot.gripper_driver (digital_output, robotiq or callback)")
    p.add_argument("--robot-host", default=None, help="robot IP for --robot ur5")
    p.add_argument("--dry-run", action="store_true", help="with --robot: print the waypoints, do not connect")


def _write(path: str, obj: dict) -> None:
    from iga_jax import io

    io.atomic_write_json(path, obj)


def _write_png(path: str, bgr) -> None:
    import cv2

    from iga_jax import io

    _, buf = cv2.imencode(".png", bgr)
    io.atomic_write_bytes(path, buf.tobytes())


def _record(path: str, rgb, depth, camera, aff, safety, *, record=None, instruction: str = "", reason: str = "") -> None:
    """--rerun: one task, the control step's inputs and its action (or the refusal reason)."""
    from iga_jax.deploy.recording import Recording

    rec = Recording.open(path)
    try:
        rec.start_task(0)
        rec.observation(rgb, depth, camera, aff, max_depth=safety.max_depth_m)
        if record is not None:
            rec.action(record, safety.gripper)
        else:
            rec.refusal(instruction, reason)
    except BaseException:
        rec.discard()
        raise
    rec.close()


def run(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    logging.basicConfig(level=logging.WARNING, format="iga control: %(message)s", stream=sys.stderr)
    from iga_jax.deploy import inputs
    from iga_jax.deploy.controller import control, refusal_record
    from iga_jax.deploy.planner import make_planner
    from iga_jax.deploy.runtime import Perception
    from iga_jax.deploy.safety import load_safety
    from iga_jax.errors import CameraError, DepthError, SafetyRefusal

    if (args.depth is None) != (args.camera is None):
        raise (DepthError if args.camera else CameraError)("3-D actions need both --depth and --camera (give both, or neither for 2-D)")
    if args.robot and args.depth is None:
        from iga_jax.errors import ConfigError

        raise ConfigError("--robot needs a 3-D action in the base frame: give --depth and --camera")
    if args.rerun:
        from iga_jax.deploy.recording import check_path, import_rerun

        check_path(args.rerun)
        import_rerun()  # a missing extra fails before any work
    safety = load_safety(args.safety)
    instruction = inputs.check_instruction(args.instruction)
    planner = make_planner(args.planner, timeout=args.llm_timeout, retries=args.llm_retries, cache_dir=args.llm_cache)
    t0 = time.perf_counter()
    rgb = inputs.load_rgb(args.rgb)
    camera = inputs.load_camera(args.camera) if args.camera else None
    depth = inputs.load_depth(args.depth, camera.depth_scale) if args.depth else None
    if camera is not None:
        inputs.check_camera_matches(camera, rgb, depth)
    scene = inputs.load_scene(args.scene, (rgb.shape[1], rgb.shape[0])) if args.scene else []
    t_inputs = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    perception = Perception(args.bundle, settings=flags.session_settings(args))
    t_load = (time.perf_counter() - t0) * 1e3
    bundle_info = {"path": str(args.bundle), "step": perception.card.get("step"), "text": perception.text_kind}
    try:
        step = control(perception, rgb, instruction, depth=depth, camera=camera, scene=scene, planner=planner, safety=safety,
                       grasp_rule=args.grasp_rule)
    except SafetyRefusal as e:
        _write(args.out, refusal_record(e, instruction=instruction, bundle=bundle_info, safety=safety.to_dict(), grasp_rule=args.grasp_rule))
        if args.overlay and getattr(e, "affordance", None) is not None:
            from iga_jax.deploy.overlay import render_refusal

            _write_png(args.overlay, render_refusal(rgb, e.affordance, instruction, str(e)))
        if args.rerun:
            _record(args.rerun, rgb, depth, camera, getattr(e, "affordance", None), safety, instruction=instruction, reason=str(e))
        raise
    result, aff = step.record, step.affordance
    result["timings_ms"] = {"inputs": round(t_inputs, 3), "bundle_load": round(t_load, 3), **result["timings_ms"]}
    result["timings_ms"]["process"] = round((time.perf_counter() - t_start) * 1e3, 3)
    result["refused"] = False
    result["bundle"] = bundle_info
    result["safety"] = safety.to_dict()
    if args.overlay:
        from iga_jax.deploy.overlay import render

        _write_png(args.overlay, render(rgb, aff, result))
    if args.rerun:
        _record(args.rerun, rgb, depth, camera, aff, safety, record=result)
    if args.robot:
        from iga_jax.deploy.robots import make_robot, waypoints

        path = waypoints(result["action"])
        result["waypoints"] = [w.to_dict() for w in path]
    # action.json exists before the robot moves: a failure mid-motion leaves the record.
    _write(args.out, result)
    if args.robot:
        robot = make_robot(args.robot, host=args.robot_host, dry_run=args.dry_run, config=safety.robot, stroke_m=safety.gripper.stroke_m)
        robot.execute(path)
    if args.timing:
        width = max(len(k) for k in result["timings_ms"])
        for k, v in result["timings_ms"].items():
            print(f"{k:<{width}}  {v:9.2f} ms", file=sys.stderr)
    a = result["action"]
    print(json.dumps({"primitive": a["primitive"], "mode": result["mode"], "planner": result["planner"]["planner"],
                      "fallback": result["fallback"], "out": args.out}))
    return 0
