"""Safety limits of the controller, from a JSON file, and the final check on every action.

    {
      "workspace": {"x": [-0.6, 0.6], "y": [-0.8, -0.2], "z": [0.0, 0.4]},   base frame, metres
      "max_depth_m": 1.5,            depth readings farther than this are treated as invalid
      "min_valid_depth_pixels": 15,  a point needs this many valid pixels in its depth window
      "depth_window_px": 5,          the window is (2r+1)^2 around the point
      "grasp_z_offset_m": 0.02,      z_g = h_g - offset (the paper's 2 cm)
      "push_length_m": 0.13,         the straight push (the paper's 13 cm) from the usual approach, 1.5 cm behind
                                     the contact; an approach found farther back lengthens the line by as much
      "pixels_per_metre": 1000,      scale of 2-D actions (no depth or camera)
      "image_margin_px": 0,          2-D actions must stay this far inside the image
      "max_target_area_m2": 0.06,    an affordance region (no scene masks) larger than this is refused
      "gripper": {"stroke_m": 0.085, ...}   the two-finger gripper (iga_jax/gripper.py: one definition
                                     that the grasp rule, this check and the simulator share)
      "descent": {"speed_mps": 0.05, "force_n": 15, "margin_m": 0.01, "start_above_m": 0.02}
                                     the guarded approach every 3-D action carries (deploy/guarded.py)
      "robot": {"speed_mps": 0.1, "acceleration": 0.3, "gripper_driver": {"type": "digital_output", ...}}
                                     the arm adapter's settings (deploy/robots/drivers.py; the controller ignores them)
    }

Every field is optional; missing ones take the defaults below (deploy/default_safety.json is the
same table, for copying, with a note on every limit under "_limits": keys starting with "_" are
ignored). A refused action raises SafetyRefusal (exit code 3) with the reason,
and the reason names the limit it hit (the field of this file, and the file). The limits
`check_action` enforces, in order:
  finite           every number of the action (point, angle, length, direction, width) is finite
  workspace        3-D points (grasp point, push start and end, the guarded descent's lowest point) inside the workspace box
  image_margin_px  2-D points inside the image, this far from its border
  gripper.stroke_m a grasp no wider than the gripper opens: `width_m` (3-D) or `width_m_estimate`
                   (2-D, at pixels_per_metre); a wider object cannot be closed on
  max_target_area_m2  when the target is the affordance map's connected region (no scene masks),
                   its area (pixels times the metric pixel area at the action's depth, or at
                   pixels_per_metre in 2-D) must not exceed this: a region that covers several
                   objects means the map has no clear peak region, and its box is no one object
Depth support (min_valid_depth_pixels) is enforced earlier, by the geometry (deploy/geometry/).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from iga_jax import io
from iga_jax.deploy.guarded import Descent
from iga_jax.deploy.robots.drivers import RobotConfig
from iga_jax.errors import ConfigError, SafetyRefusal
from iga_jax.gripper import Gripper


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """The limits of the module docstring, one field each (metres, pixels, square metres).

    workspace: base-frame box {x, y, z: (min, max)} every 3-D point must lie in.
    max_depth_m / min_valid_depth_pixels / depth_window_px: depth readings farther than
      max_depth_m are invalid; a point needs min_valid_depth_pixels valid ones in its window.
    grasp_z_offset_m / push_length_m: how actions are built (not limits). The push's height is
      planned from the height map (deploy/geometry/push.py, plan_push), not configured.
    pixels_per_metre: the scale of 2-D actions. image_margin_px: 2-D points stay this far inside.
    max_target_area_m2: the largest affordance region (no scene masks) an action may target.
    gripper: the two-finger gripper (iga_jax/gripper.py); a grasp wider than gripper.stroke_m is refused.
    descent: the guarded approach's speed, force and margins (deploy/guarded.py).
    robot: the arm adapter's speeds and gripper driver (deploy/robots/drivers.py).
    """

    workspace: dict[str, tuple[float, float]] = dataclasses.field(
        default_factory=lambda: {"x": (-1.0, 1.0), "y": (-1.0, 1.0), "z": (-0.05, 0.8)}
    )
    max_depth_m: float = 2.0
    min_valid_depth_pixels: int = 15
    depth_window_px: int = 5
    grasp_z_offset_m: float = 0.02
    push_length_m: float = 0.13
    pixels_per_metre: float = 1000.0
    image_margin_px: int = 0
    # Above the largest single object the robot is set up for: the evaluation set's frying pan with its
    # handle covers 0.041 m^2 seen from above, and its ground-truth push region must pass (0.02, the
    # first value, refused 6 of its 120 tasks). A region past this covers several objects at once.
    max_target_area_m2: float = 0.06
    gripper: Gripper = dataclasses.field(default_factory=Gripper)
    descent: Descent = dataclasses.field(default_factory=Descent)
    robot: RobotConfig = dataclasses.field(default_factory=RobotConfig)
    source: str = "built-in defaults"

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["workspace"] = {k: list(v) for k, v in self.workspace.items()}
        d["robot"] = self.robot.to_dict()
        return d


def load_safety(path: str | Path | None) -> SafetyConfig:
    if path is None:
        return SafetyConfig()
    p = Path(path)
    raw = io.read_json(p, ConfigError, name=f"safety config {p}", expect=dict)
    fields = {f.name for f in dataclasses.fields(SafetyConfig)} - {"source"}
    raw = {k: v for k, v in raw.items() if not k.startswith("_")}  # "_doc", "_limits": notes for people
    if "push_z_offset_m" in raw:  # safety files copied from default_safety.json before it was dropped have it
        raise ConfigError(
            f"safety config {p}: push_z_offset_m is no longer a setting (it never changed the push, whose height "
            "is planned from the depth seen around the object: deploy/geometry/push.py, plan_push); delete the field"
        )
    unknown = set(raw) - fields
    if unknown:
        raise ConfigError(f"safety config {p}: unknown field(s) {sorted(unknown)} (known: {sorted(fields)})")
    kw: dict[str, Any] = {"source": str(p)}
    if "workspace" in raw:
        ws = raw["workspace"]
        if not isinstance(ws, dict) or set(ws) != {"x", "y", "z"}:
            raise ConfigError(f"safety config {p}: workspace: expected {{'x': [min, max], 'y': [...], 'z': [...]}}")
        bounds = {}
        for axis, b in ws.items():
            if not (isinstance(b, list) and len(b) == 2 and all(isinstance(x, int | float) for x in b) and b[0] < b[1]):
                raise ConfigError(f"safety config {p}: workspace.{axis}: expected [min, max] with min < max, found {b!r}")
            bounds[axis] = (float(b[0]), float(b[1]))
        kw["workspace"] = bounds
    if "gripper" in raw:
        kw["gripper"] = Gripper.from_dict(raw["gripper"], where=f"safety config {p}: gripper")
    if "descent" in raw:
        kw["descent"] = Descent.from_dict(raw["descent"], where=f"safety config {p}: descent")
    if "robot" in raw:
        kw["robot"] = RobotConfig.from_dict(raw["robot"], where=f"safety config {p}: robot")
    for name in fields - {"workspace", "gripper", "descent", "robot"}:
        if name in raw:
            value = raw[name]
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"safety config {p}: {name}: expected a non-negative number, found {value!r}")
            kw[name] = int(value) if name in ("min_valid_depth_pixels", "depth_window_px", "image_margin_px") else float(value)
    cfg = SafetyConfig(**kw)
    if cfg.max_depth_m <= 0 or cfg.push_length_m <= 0 or cfg.pixels_per_metre <= 0:
        raise ConfigError(f"safety config {p}: max_depth_m, push_length_m and pixels_per_metre must be positive")
    return cfg


def _finite(values: list[float], what: str) -> None:
    if not all(math.isfinite(float(x)) for x in values):
        raise SafetyRefusal(f"the {what} is not finite ({values}); refusing to emit it (limit: finite numbers only)")


def _points(action: dict[str, Any]) -> list[tuple[str, list[float]]]:
    if action["primitive"] == "grasp":
        out = [("grasp point", action["position"])]
    else:
        out = [("push start", action["start"]), ("push end", action["end"])]
    g = action.get("guarded")
    if g is not None:  # the deepest the guarded approach may go is a point the robot receives too
        x, y = out[0][1][:2]
        out.append(("guarded descent's lowest point", [x, y, g["until_z"]]))
    return out


def check_action(
    action: dict[str, Any],
    cfg: SafetyConfig,
    image_size: tuple[int, int] | None = None,
    target: dict[str, Any] | None = None,
    intrinsics: Any = None,
) -> None:
    """Refuse (SafetyRefusal, exit 3) an action that breaks a limit of the module docstring.

    3-D actions are checked against the workspace box; 2-D ones against the image (`image_size`
    = (width, height)) less `image_margin_px`. Grasps are checked against the gripper's stroke.
    `target` (the controller's target record: "source", "mask_area_px") and `intrinsics` (fx, fy
    of the camera, for 3-D) let the target's area be checked; without them that check is skipped.
    Reads only the action's own fields, never how they were computed.
    """
    for key in ("angle_deg", "length"):
        if key in action:
            _finite([action[key]], key.replace("_deg", " angle"))
    if "direction" in action:
        _finite(action["direction"], "push direction")
    for what, p in _points(action):
        _finite(p, what)
        if action["frame"] == "base":
            for axis, x in zip("xyz", p, strict=True):
                lo, hi = cfg.workspace[axis]
                if not lo <= x <= hi:
                    raise SafetyRefusal(
                        f"the {what} {[round(c, 4) for c in p]} is outside the workspace: {axis}={x:.4f} not in "
                        f"[{lo}, {hi}] (limit workspace.{axis}, {cfg.source})"
                    )
        else:
            w, h = image_size
            m = cfg.image_margin_px
            if not (m <= p[0] <= w - 1 - m and m <= p[1] <= h - 1 - m):
                raise SafetyRefusal(
                    f"the {what} ({p[0]:.1f}, {p[1]:.1f}) px is outside the image {w}x{h} "
                    f"(limit image_margin_px = {m}, {cfg.source})"
                )
    if action["primitive"] == "grasp":
        _check_width(action, cfg)
    if target is not None:
        _check_target_area(action, cfg, target, intrinsics)


def _check_width(action: dict[str, Any], cfg: SafetyConfig) -> None:
    key = "width_m" if action["frame"] == "base" else "width_m_estimate"
    if key not in action:
        raise SafetyRefusal(f"the grasp has no {key}: its opening cannot be checked against gripper.stroke_m; refusing it")
    width = float(action[key])
    _finite([width], "grasp width")
    stroke = cfg.gripper.stroke_m
    if width > stroke:
        raise SafetyRefusal(
            f"the grasp is {width:.4f} m wide ({key}), wider than the gripper opens: limit gripper.stroke_m = "
            f"{stroke} m ({cfg.source})"
        )


def target_area_m2(action: dict[str, Any], cfg: SafetyConfig, target: dict[str, Any], intrinsics: Any = None) -> float | None:
    """The target region's area in square metres, or None when the action carries no scale for it."""
    n = float(target.get("mask_area_px", 0))
    if action["frame"] == "base":
        if intrinsics is None or "depth" not in action:
            return None
        d = float(action["depth"])
        return n * (d / intrinsics.fx) * (d / intrinsics.fy)  # a pixel's footprint at depth d (pinhole)
    return n / cfg.pixels_per_metre**2


def _check_target_area(action: dict[str, Any], cfg: SafetyConfig, target: dict[str, Any], intrinsics: Any) -> None:
    # A scene mask is one object by construction; only the map's own region can span several.
    if target.get("source") != "affordance":
        return
    area = target_area_m2(action, cfg, target, intrinsics)
    if area is None:
        return
    _finite([area], "target area")
    if area > cfg.max_target_area_m2:
        raise SafetyRefusal(
            f"the target region is {area:.4f} m^2 ({int(target.get('mask_area_px', 0))} px), more than one object's worth: "
            f"the affordance map has no clear peak region (limit max_target_area_m2 = {cfg.max_target_area_m2} m^2, {cfg.source})"
        )
