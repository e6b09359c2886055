"""The controller: RGB (+ depth, camera, scene) + instruction -> a checked grasp or push.

    perception = iga_jax.deploy.runtime.Perception(bundle)      # or any `Perception` (closedloop's maps)
    result = control(perception, rgb, "push the mug to the left", depth=d, camera=cam)
    result.record                                       # action.json's content; result["action"] reads it
    result.affordance                                   # [H, W] the map it acted on (for --overlay)

Stages (each timed into result["timings_ms"]): preprocess, vision, text, decoder, plan, target,
action, safety. A refused action raises SafetyRefusal (exit code 3); nothing non-finite is
ever returned. `action_record` / `refusal_record` build every action.json (`iga control`,
`iga serve`, the closed-loop report) with the one format name and version.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Protocol

import cv2
import numpy as np

from iga_jax.deploy import geometry
from iga_jax.deploy.depth import clean_depth
from iga_jax.deploy.flags import (  # the rules are described there, with the flag
    DEFAULT_GRASP_RULE,
    GRASP_RULES,
)
from iga_jax.deploy.guarded import guarded_descent
from iga_jax.deploy.inputs import Camera, SceneObject, check_camera_matches, check_instruction, check_rgb
from iga_jax.deploy.planner import Decision, SceneSummary, rules_plan
from iga_jax.deploy.safety import SafetyConfig, check_action
from iga_jax.errors import SafetyRefusal
from iga_jax.geometry import box_from_mask

ACTION_FORMAT = "iga-action"
ACTION_VERSION = 1
COMPONENT_THRESHOLD = 0.5  # without detections, the target is the region >= this fraction of the peak


class Perception(Protocol):
    """What the controller asks of perception: iga_jax.deploy.runtime.Perception (the bundle's ONNX models)
    and iga_jax.closedloop.methods' MapPerception (a given map, no model) implement it."""

    def text_embedding(self, instruction: str) -> np.ndarray: ...

    def pixels(self, rgb: np.ndarray) -> np.ndarray: ...

    def vision_features(self, pixels: np.ndarray) -> np.ndarray: ...

    def affordance(self, features: np.ndarray, text: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray: ...


@dataclasses.dataclass(frozen=True)
class ControlResult(Mapping[str, Any]):
    """One control step: `record` is what action.json holds (and what reading the result by key reads);
    `affordance` is the [H, W] map acted on, which action.json does not hold."""

    record: dict[str, Any]
    affordance: np.ndarray

    def __getitem__(self, key: str) -> Any:
        return self.record[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.record)

    def __len__(self) -> int:
        return len(self.record)


def action_record(**fields: Any) -> dict[str, Any]:
    """An action.json object: the format name and version, then `fields`."""
    return {"format": ACTION_FORMAT, "version": ACTION_VERSION, **fields}


def refusal_record(error: Exception, **fields: Any) -> dict[str, Any]:
    """The action.json of a refused step: `refused`, the reason and the exit code, then `fields`."""
    return action_record(refused=True, reason=str(error), exit_code=getattr(error, "exit_code", 3), action=None, **fields)


class Timer:
    def __init__(self):
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = round((now - self._t) * 1e3, 3)
        self._t = now


def peak_in(aff: np.ndarray, mask: np.ndarray) -> tuple[int, int]:
    """(u, v) of the affordance maximum inside `mask` (the mask's centre-most pixel if all zero)."""
    masked = np.where(mask, aff, -np.inf)
    v, u = np.unravel_index(int(np.argmax(masked)), aff.shape)
    if not np.isfinite(masked[v, u]) or masked[v, u] <= 0:
        # No affordance on the object: take the pixel deepest inside the mask rather than a corner.
        dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
        v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(u), int(v)


def affordance_component(aff: np.ndarray, threshold: float = COMPONENT_THRESHOLD) -> np.ndarray:
    """The connected region around the global peak where aff >= threshold * peak."""
    top = float(aff.max())
    if not np.isfinite(top) or top <= 0:
        raise SafetyRefusal("the affordance map is zero everywhere: the model sees nothing to act on")
    v, u = np.unravel_index(int(np.argmax(aff)), aff.shape)
    _, labels = cv2.connectedComponents((aff >= threshold * top).astype(np.uint8), connectivity=8)
    return labels == labels[v, u]


def select_target(aff: np.ndarray, objects: Sequence[SceneObject], decision: Decision) -> tuple[int | None, np.ndarray, str]:
    """(object index or None, target mask, how it was chosen)."""
    if objects:
        if decision.target is not None:
            return decision.target, objects[decision.target].mask, "named in the instruction" if decision.planner == "rules" else "chosen by the planner"
        mass = [float(aff[o.mask].sum()) for o in objects]
        i = int(np.argmax(mass))
        return i, objects[i].mask, "most affordance inside its mask"
    return None, affordance_component(aff), "affordance connected component"


def _scene_summary(objects: Sequence[SceneObject], image_size: tuple[int, int]) -> SceneSummary:
    return SceneSummary([o.category for o in objects], [o.box for o in objects], image_size)


def control(
    perception: Perception,
    rgb: np.ndarray,
    instruction: str,
    *,
    depth: np.ndarray | None = None,
    camera: Camera | None = None,
    scene: Sequence[SceneObject] = (),
    planner: Any = None,
    safety: SafetyConfig | None = None,
    grasp_rule: str = DEFAULT_GRASP_RULE,
) -> ControlResult:
    """Run the whole perception-to-action path; see the module docstring."""
    if grasp_rule not in GRASP_RULES:
        from iga_jax.errors import ConfigError

        raise ConfigError(f"grasp rule: expected one of {', '.join(GRASP_RULES)}, found {grasp_rule!r}")
    safety = safety or SafetyConfig()
    timer = Timer()
    instruction = check_instruction(instruction)
    rgb = check_rgb(rgb)
    h, w = rgb.shape[:2]
    three_d = depth is not None and camera is not None
    if three_d:
        check_camera_matches(camera, rgb, depth)
    # The text lookup is cheap and may refuse the instruction: do it before the vision tower.
    timer.lap("checks")
    text = perception.text_embedding(instruction)
    timer.lap("text")
    pixels = perception.pixels(rgb)
    timer.lap("preprocess")
    feats = perception.vision_features(pixels)
    timer.lap("vision")
    aff = perception.affordance(feats, text, (h, w))
    if not np.isfinite(aff).all():
        raise SafetyRefusal("the affordance map has non-finite values (a corrupt model or input)")
    timer.lap("decoder")

    try:
        gv, gu = np.unravel_index(int(np.argmax(aff)), aff.shape)
        summary = _scene_summary(scene, (w, h))
        # For 2-D the push length in pixels is the configured scale; in 3-D only the direction of
        # the planner's end point matters, so any length on screen will do.
        push_len_px = safety.push_length_m * safety.pixels_per_metre if not three_d else 0.25 * min(w, h)
        if planner is None:
            decision = rules_plan(instruction, summary, (float(gu), float(gv)), push_len_px)
        else:
            decision = planner.plan(instruction, summary, rgb, (float(gu), float(gv)), push_len_px)
        timer.lap("plan")

        index, mask, how = select_target(aff, scene, decision)
        u, v = peak_in(aff, mask)
        box = geometry.rotated_box(mask)
        target = {
            "source": "scene" if scene else "affordance",
            "index": index,
            "category": scene[index].category if index is not None else None,
            "box": [float(x) for x in scene[index].box] if index is not None else [float(x) for x in box_from_mask(mask)],
            "chosen_by": how,
            "mask_area_px": int(mask.sum()),
            "peak_px": [u, v],
            "peak_value": float(aff[v, u]),
            "rotated_box_px": box.corners.round(2).tolist(),
        }
        timer.lap("target")

        end_hint = None
        end_is_place = False  # the end pixel is a place in the scene (a goal object, an LLM's point), not a direction
        if decision.primitive == "push":
            end_hint = decision.end_point
            end_is_place = not decision.end_relative
            if decision.end_relative:  # a direction word: re-anchor at the target's own affordance peak
                end_hint = (u + end_hint[0] - gu, v + end_hint[1] - gv)
        if three_d:
            K, T = camera.intrinsics, camera.T_base_camera
            # A real camera's frame: noise, flying pixels at edges, holes (deploy/depth.py); an exact
            # frame passes through unchanged.
            cleaned = clean_depth(depth, max_depth=safety.max_depth_m)
            depth = cleaned.depth
            frame = geometry.DepthFrame(depth, K, T, radius=safety.depth_window_px, max_depth=safety.max_depth_m, min_valid=safety.min_valid_depth_pixels)
            if decision.primitive == "grasp" and grasp_rule == "map":
                action = geometry.grasp_3d_map(aff, mask, (u, v), frame, safety.gripper, z_offset=safety.grasp_z_offset_m)
            elif decision.primitive == "grasp":
                action = geometry.grasp_3d(box, (u, v), frame, z_offset=safety.grasp_z_offset_m)
                # The paper sets no opening: the gripper opens fully, as it did on the paper's robot.
                action.update(rule="paper", opening_m=safety.gripper.stroke_m)
            else:
                action = geometry.push_3d_planned((u, v), end_hint, frame, safety.gripper, length_m=safety.push_length_m, end_is_place=end_is_place)
        else:
            if decision.primitive == "grasp":
                action = geometry.grasp_2d(box, (u, v), safety.pixels_per_metre)
                action["rule"] = "paper"  # without depth only the image's rotated box is known
            else:
                action = geometry.push_2d((float(u), float(v)), end_hint, safety.push_length_m, safety.pixels_per_metre)
        if three_d:
            action["depth_noise"] = {"rms_at_1m_m": round(cleaned.noise_coeff, 5), "flying_pixels_removed": cleaned.flying,
                                     "holes_filled": cleaned.filled, "smoothed": cleaned.smoothed}
            action["guarded"] = guarded_descent(action, safety.descent)
        timer.lap("action")
        check_action(action, safety, (w, h), target=target, intrinsics=camera.intrinsics if three_d else None)
        timer.lap("safety")
        timings = dict(timer.ms)
        timings["total"] = round(sum(timings.values()), 3)
        record = action_record(
            mode="3d" if three_d else "2d",
            instruction=instruction,
            action=action,
            target=target,
            planner=decision.to_dict(),
            grasp_rule=grasp_rule if three_d else "paper",
            fallback=bool(decision.fallback),
            image_size=[w, h],
            overlay=_overlay_geometry(action, box, (u, v), end_hint, camera if three_d else None),
            timings_ms=timings,
        )
        return ControlResult(record, aff)
    except SafetyRefusal as e:
        e.affordance = aff  # what the model saw: `iga control --overlay` draws it beside the reason
        raise


def _overlay_geometry(action, box, peak, end_hint, camera) -> dict[str, Any]:
    """Image-space drawing hints: where the grasp and jaw axis, or the push arrow, are on screen."""
    if camera is not None and action.get("rule") == "map":
        K, T = camera.intrinsics, camera.T_base_camera
        x, y, _ = action["position"]
        a = np.radians(action["angle_deg"])
        half = action["opening_m"] / 2
        top = action["surface_height"]
        e0 = geometry.project(K, T, [x - np.cos(a) * half, y - np.sin(a) * half, top])
        e1 = geometry.project(K, T, [x + np.cos(a) * half, y + np.sin(a) * half, top])
        d = e1 - e0
        n = max(float(np.linalg.norm(d)), 1e-9)
        return {"point": ((e0 + e1) / 2).tolist(), "jaw_dir": (d / n).tolist(), "jaw_len_px": n}
    if camera is not None and action["primitive"] == "push" and "approach" in action:
        K, T = camera.intrinsics, camera.T_base_camera
        return {"start": geometry.project(K, T, action["approach"]).tolist(), "end": geometry.project(K, T, action["end"]).tolist(),
                "contact": geometry.project(K, T, action["contact"]).tolist()}
    if action["primitive"] == "grasp":
        return {"point": list(peak), "jaw_dir": list(box.short_dir), "jaw_len_px": max(box.short_len * 1.4, 12.0)}
    if camera is None:
        return {"start": action["start"], "end": action["end"]}
    s = np.asarray(peak, np.float64)
    d = np.asarray(end_hint, np.float64) - s
    n = float(np.linalg.norm(d))
    length_px = action["length"] * camera.intrinsics.fx / max(action["depth"], 1e-6)
    e = s + d / max(n, 1e-9) * length_px
    return {"start": s.tolist(), "end": e.tolist()}
