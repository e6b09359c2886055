"""The methods compared in closed loop: each maps an observation to a controller result.

An observation is what a robot has (`Observation`): RGB, metric depth, the camera, the
instruction, and the scene's detections (category, box, mask). Every method runs the same
controller (`iga_jax.deploy.controller.control`: the rules planner, target selection, grasp/push
geometry, safety check); only the affordance map differs:

    iganet, iganet-noaug   the bundle's affordance map (onnxruntime), acted on where it peaks
    box-center-gt          a map peaked at the centre of the target's ground-truth box
    box-center-owl         the same at the centre of OWL-ViT's best box for the target's category
                           (closedloop/owl.py: --owl, else the bundle's own vision encoder; offline
                           that is a random-weight checkpoint, whose boxes are noise)
    affordance-gt          the task's ground-truth affordance map (the instructed part's mask, blurred
                           as in the dataset): the ceiling of any affordance model through this
                           controller, planner and executor

The box-centre methods are the paper's GPT+ViT / GPT+DINO analogues: the instruction's target
is found by the same planner (the rules planner here, not GPT-4), then the robot acts at the
centre of that object's box with the jaws across its short side. Detections are passed to the
planner only (to name objects and push goals); the controller acts on the affordance map, so the
model's part-level map, not a detector's mask, chooses where the gripper goes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from iga_jax.errors import ConfigError

METHODS = ("iganet", "iganet-noaug", "box-center-owl", "box-center-gt", "affordance-gt")
LABELS = {
    "iganet": "IGANet (bundle)",
    "iganet-noaug": "IGANet w/o augmentation",
    "box-center-owl": "Box centre, OWL-ViT boxes for the target's category (GPT+ViT/DINO analogue, rules planner)",
    "box-center-gt": "Box centre, ground-truth boxes (upper bound of box-centre methods, rules planner)",
    "affordance-gt": "Ground-truth affordance map (ceiling of affordance models, rules planner)",
}


@dataclasses.dataclass
class Detection:
    category: str
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 pixels (x1, y1 exclusive)
    mask: np.ndarray | None = None


@dataclasses.dataclass
class Observation:
    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] float32 metres, 0 = no reading
    camera: Any  # iga_jax.deploy.inputs.Camera
    instruction: str
    detections: Sequence[Detection]
    gt_affordance: np.ndarray | None = None  # [H, W] the task's ground-truth map (affordance-gt only reads it)


class ScenePlanner:
    """The rules planner, told the scene's detections (the controller then acts on the map alone)."""

    def __init__(self, detections: Sequence[Detection], image_size: tuple[int, int]):
        from iga_jax.deploy.planner import SceneSummary

        self.summary = SceneSummary([d.category for d in detections], [d.box for d in detections], image_size)

    def plan(self, instruction, summary, rgb, start, push_len_px):
        from iga_jax.deploy.planner import rules_plan

        return rules_plan(instruction, self.summary, start, push_len_px)


def box_map(box: Sequence[float], hw: tuple[int, int]) -> np.ndarray:
    """A map over `box` that peaks at its centre: 1 - max(|dx| / half width, |dy| / half height).

    Its >= 50% region (the controller's target component) is the box shrunk by half around
    its centre, with the box's aspect, so the grasp lands on the centre, jaws across the short side.
    """
    h, w = hw
    x0, y0, x1, y1 = box
    cx, cy = (x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0
    hx, hy = max((x1 - x0) / 2.0, 1.0), max((y1 - y0) / 2.0, 1.0)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    return np.clip(1.0 - np.maximum(np.abs(u - cx) / hx, np.abs(v - cy) / hy), 0.0, None).astype(np.float32)


class MapPerception:
    """The controller's `Perception` (iga_jax.deploy.controller) answering with a given affordance map: no model runs."""

    def __init__(self, aff: np.ndarray | None = None):
        self.aff = aff
        self._instruction = None

    def text_embedding(self, instruction: str) -> np.ndarray:
        self._instruction = instruction
        return np.zeros((1, 1), np.float32)

    def pixels(self, rgb: np.ndarray) -> np.ndarray:
        return rgb

    def vision_features(self, pixels: np.ndarray) -> np.ndarray:
        return pixels

    def affordance(self, features: np.ndarray, text: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
        return self.aff


class BoxCenterPerception(MapPerception):
    """`box_map` of the target's box; the target is the planner's reading of the instruction."""

    def __init__(self, boxes_for: Any):
        super().__init__()
        self.boxes_for = boxes_for  # (instruction) -> box or None

    def affordance(self, features: np.ndarray, text: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
        box = self.boxes_for(self._instruction)
        return np.zeros(image_hw, np.float32) if box is None else box_map(box, image_hw)


def planner_target(instruction: str, detections: Sequence[Detection], image_size: tuple[int, int]) -> int | None:
    """The detection the rules planner reads as the instruction's target (None if it names none)."""
    from iga_jax.deploy.planner import SceneSummary, rules_plan
    from iga_jax.errors import IgaError

    summary = SceneSummary([d.category for d in detections], [d.box for d in detections], image_size)
    try:
        return rules_plan(instruction, summary, (0.0, 0.0), 1.0).target
    except IgaError:
        # A push with no direction the planner understands still names its object.
        from iga_jax.deploy.planner import _find_category

        return _find_category(instruction, summary.categories)


@dataclasses.dataclass(frozen=True)
class Acted:
    """What a method did: the controller's result (its action record and the map acted on) and what
    the method saw that the record does not hold (`info`: e.g. the box a box-centre method used)."""

    result: Any  # iga_jax.deploy.controller.ControlResult
    info: dict[str, Any] | None = None


class Method:
    """name, and act(obs) -> Acted; raises IgaError to refuse."""

    name: str
    grasp_rule: str = "map"  # iga_jax.deploy.controller's grasp rule (GRASP_RULES); every method gets the same one
    gripper: Any = None  # iga_jax.gripper.Gripper: the controller plans for it and the executor builds it
    safety: Any = None  # iga_jax.deploy.safety.SafetyConfig with that gripper (else the defaults)

    def act(self, obs: Observation) -> Acted:
        raise NotImplementedError


def _control(perception, obs: Observation, method: Method) -> Any:
    from iga_jax.deploy.controller import control

    h, w = obs.rgb.shape[:2]
    return control(perception, obs.rgb, obs.instruction, depth=obs.depth, camera=obs.camera, scene=(), planner=ScenePlanner(obs.detections, (w, h)),
                   grasp_rule=method.grasp_rule, safety=method.safety)


def _control_recording(perception, obs: Observation, info: dict[str, Any], method: Method) -> Acted:
    """`_control`, with what the method saw (`info`: its box) kept for the task's record, refused or not."""
    from iga_jax.errors import IgaError

    try:
        result = _control(perception, obs, method)
    except IgaError as e:
        e.method_info = info  # iga_jax.closedloop.run records it with the refusal
        raise
    return Acted(result, info)


class BundleMethod(Method):
    def __init__(self, name: str, bundle: str, threads: int | None = 1):
        from iga_jax.deploy.runtime import Perception

        self.name, self.bundle = name, bundle
        self.perception = Perception(bundle, threads=threads)

    def act(self, obs: Observation) -> Acted:
        return Acted(_control(self.perception, obs, self))


class BoxCenter(Method):
    """Act at the centre of a box for the planner's target; `locate` finds the box for that detection
    and says what to record about it (the task's `method_info.box`)."""

    def locate(self, obs: Observation, det: Detection) -> tuple[Sequence[float] | None, dict[str, Any]]:
        raise NotImplementedError

    def act(self, obs: Observation) -> Acted:
        h, w = obs.rgb.shape[:2]
        info: dict[str, Any] = {}

        def boxes_for(instruction):
            i = planner_target(instruction, obs.detections, (w, h))
            if i is None:
                return None
            box, info["box"] = self.locate(obs, obs.detections[i])
            return box

        return _control_recording(BoxCenterPerception(boxes_for), obs, info, self)


class BoxCenterGT(BoxCenter):
    name = "box-center-gt"

    def locate(self, obs: Observation, det: Detection) -> tuple[Sequence[float] | None, dict[str, Any]]:
        return det.box, {"source": "ground truth", "category": det.category, "box": [round(float(v), 2) for v in det.box]}


class BoxCenterOwl(BoxCenter):
    """The centre of OWL-ViT's best box for the target's category (closedloop/owl.py).

    The planner reads the instruction's target among the scene's objects, as for box-center-gt;
    the method is then told that object's category name (the paper's GPT+ViT gets the object's
    name from GPT) and queries the detector with it. The highest-scoring box is used even below
    the threshold; the task's result records the box, its score and whether it passed.
    """

    name = "box-center-owl"

    def __init__(self, model: str, threshold: float | None = None, threads: int | None = 1, detector: Any = None):
        from iga_jax.closedloop import owl

        self.detector = detector or owl.OwlDetector.load(model, threshold=owl.DEFAULT_THRESHOLD if threshold is None else threshold, threads=threads)

    def locate(self, obs: Observation, det: Detection) -> tuple[Sequence[float] | None, dict[str, Any]]:
        found = self.detector.detect(obs.rgb, det.category)
        if found is None:
            return None, {"source": "owl-vit", "category": det.category, "box": None}
        return found.box, {"source": "owl-vit", "category": det.category, **found.to_dict()}


class AffordanceGT(Method):
    """The task's ground-truth affordance map through the same controller: what a perfect model gets.

    The map is `iga_jax.data.dataset.mask_to_affordance` of the instructed part's mask, the same function
    that wrote the dataset's affordance_<task>.png; the evaluator derives the mask from the render's
    segmentation, which equals the stored one (the render equals the stored rgb.png).
    """

    name = "affordance-gt"

    def act(self, obs: Observation) -> Acted:
        if obs.gt_affordance is None:
            raise ConfigError("affordance-gt needs the task's ground-truth map (Observation.gt_affordance)")
        return _control_recording(MapPerception(obs.gt_affordance), obs, {"map": "ground truth"}, self)


def make_method(name: str, *, bundle: str | None, bundle_noaug: str | None, owl: str | None, threads: int | None = 1,
                owl_threshold: float | None = None, grasp_rule: str | None = None, gripper: dict | None = None, **_info: Any) -> Method:
    """The method `name` (its inputs as `iga eval sim` passes them; `_info` is what the report records only).

    grasp_rule and gripper (iga_jax.gripper.Gripper's fields) are the controller's, the same for every method.
    """
    from iga_jax.deploy.safety import SafetyConfig
    from iga_jax.gripper import Gripper

    m = _make_method(name, bundle=bundle, bundle_noaug=bundle_noaug, owl=owl, threads=threads, owl_threshold=owl_threshold)
    if grasp_rule is not None:
        m.grasp_rule = grasp_rule
    m.gripper = Gripper.from_dict(gripper) if gripper else Gripper()
    m.safety = SafetyConfig(gripper=m.gripper)
    return m


def _make_method(name: str, *, bundle: str | None, bundle_noaug: str | None, owl: str | None, threads: int | None, owl_threshold: float | None) -> Method:
    if name == "iganet":
        if not bundle:
            raise ConfigError("method iganet needs --bundle (a directory written by 'iga export')")
        return BundleMethod(name, bundle, threads)
    if name == "iganet-noaug":
        if not bundle_noaug:
            raise ConfigError("method iganet-noaug needs --bundle-noaug (a bundle trained with the same budget on the unaugmented set)")
        return BundleMethod(name, bundle_noaug, threads)
    if name == "box-center-gt":
        return BoxCenterGT()
    if name == "affordance-gt":
        return AffordanceGT()
    if name == "box-center-owl":
        if not owl:
            # Workers are normally handed the resolved checkpoint; resolve here too for direct callers.
            from iga_jax.closedloop import owl as owl_lib

            src = owl_lib.resolve_source(None, bundle, bundle_noaug)
            owl_lib.ensure_processor(src)
            owl = src.model
        return BoxCenterOwl(owl, owl_threshold, threads)
    raise ConfigError(f"--methods: unknown method {name!r} (expected some of {', '.join(METHODS)})")
