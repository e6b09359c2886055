"""Planners: instruction + scene -> grasp or push, and for a push the end point (image pixels).

- `rules` (offline default): an intent grammar. Push verbs (push, slide, shove, nudge, move) make
  a push, anything else a grasp. A push goes toward "the <category>" named after toward/towards/
  to/next to, or along a direction word: left (-u), right (+u), up/forward/away (-v),
  down/back/backward/closer (+v), in the image frame. "Forward" is away from the camera as seen
  in the image, which is the robot's forward for a camera facing the robot.
- `llm:<model>`: an OpenAI-compatible chat-completions endpoint (OPENAI_BASE_URL, OPENAI_API_KEY)
  with the image, the scene's categories and boxes and the instruction; the reply must be strict
  JSON. Timeouts, HTTP errors and invalid replies are retried, then the rules planner decides
  and the fallback and its reason go into action.json. Replies are cached on disk by request hash.

stdlib + numpy only: the robot PC needs no HTTP client package.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import logging
import os
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iga_jax.errors import ConfigError, PlannerError
from iga_jax.instructions import (
    DIRECTIONS,
    GRASP_VERBS,
    PUSH_VERBS,
    goal_clause,
    goal_is_direction,
    plain_text,
    plain_words,
)

log = logging.getLogger("iga.planner")

# The grammar's words and the goal clause are iga_jax.instructions', shared with the text the
# decoder reads (instructions.affordance_text drops the goal clause this planner reads).


@dataclasses.dataclass
class Decision:
    primitive: str  # "grasp" | "push"
    end_point: tuple[float, float] | None = None  # push end hint, image pixels (only its direction is used)
    target: int | None = None  # index into the scene objects, if the planner chose one
    reason: str = ""
    planner: str = "rules"
    fallback: bool = False
    fallback_reason: str | None = None
    cached: bool = False
    # end_point is the start plus a direction word's offset, not a place in the scene: the
    # controller re-anchors it at the target's own affordance peak.
    end_relative: bool = False

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["end_point"] = None if self.end_point is None else [float(x) for x in self.end_point]
        return d


@dataclasses.dataclass(frozen=True)
class SceneSummary:
    """What a planner sees of the scene: categories and boxes (pixels), and the image size."""

    categories: Sequence[str]
    boxes: Sequence[tuple[float, float, float, float]]
    image_size: tuple[int, int]  # (width, height)


def _find_category(phrase: str, categories: Sequence[str]) -> int | None:
    """The scene object whose category (or its last word, e.g. 'cup' for 'coffee cup') is in `phrase`."""
    low = f" {' '.join(plain_words(phrase))} "
    best = None
    for i, c in enumerate(categories):
        full = " ".join(plain_words(c))
        if full and f" {full} " in low:
            pos = low.index(f" {full} ")
            if best is None or pos < best[0]:
                best = (pos, i)
    if best is None:
        for i, c in enumerate(categories):
            ws = plain_words(c)
            if ws and f" {ws[-1]} " in low:
                pos = low.index(f" {ws[-1]} ")
                if best is None or pos < best[0]:
                    best = (pos, i)
    return None if best is None else best[1]


def rules_plan(instruction: str, scene: SceneSummary, start: tuple[float, float], push_len_px: float) -> Decision:
    """The offline intent grammar (see the module docstring)."""
    words = plain_words(instruction)
    is_push = any(w in PUSH_VERBS for w in words)
    if not is_push:
        verb = next((w for w in words if w in GRASP_VERBS), None)
        target = _find_category(instruction, scene.categories)
        return Decision("grasp", target=target, reason=f"grasp verb {verb!r}" if verb else "no push verb: grasp by default")
    low = plain_text(instruction)
    words = low.split()
    m = goal_clause(low)
    verb_pos = next(i for i, w in enumerate(words) if w in PUSH_VERBS)
    subject = " ".join(words[verb_pos + 1 :])
    goal_phrase = m.group(1) if m else ""
    target = _find_category(subject[: len(subject) - len(goal_phrase)] if goal_phrase else subject, scene.categories)
    if target is None:  # the verb comes last: "bring the mug closer to the bowl by pushing"
        target = _find_category(low[: m.start()] if m else low, scene.categories)
    if goal_phrase and not goal_is_direction(goal_phrase):  # "to the left of the bowl" is a direction, as to the decoder
        goal = _find_category(goal_phrase, scene.categories)
        if goal is not None and goal != target:
            x0, y0, x1, y1 = scene.boxes[goal]
            end = ((x0 + x1) / 2.0, (y0 + y1) / 2.0)
            if np.hypot(end[0] - start[0], end[1] - start[1]) > 1e-6:
                return Decision("push", end_point=end, target=target, reason=f"toward the {scene.categories[goal]}")
    for w in reversed(words):  # the last direction word wins: "push it left, no, right"
        if w in DIRECTIONS:
            du, dv = DIRECTIONS[w]
            return Decision("push", end_point=(start[0] + du * push_len_px, start[1] + dv * push_len_px), target=target, reason=f"direction {w!r}",
                            end_relative=True)
    raise PlannerError(
        f"push instruction {instruction!r} has no direction: say left/right/forward/back, or 'toward the <object>' "
        f"with an object of the scene ({', '.join(scene.categories) or 'none given'})"
    )


# --- LLM planner -------------------------------------------------------------------------------

SYSTEM_PROMPT = (
    "You plan one tabletop robot action. Reply with a single JSON object and nothing else: "
    '{"primitive": "grasp" | "push", "target": <index of the object to act on, or null>, '
    '"end_point": [u, v] in image pixels where a push should move the object (null for a grasp), '
    '"reason": "<short>"}. Image pixels: u to the right, v down, origin top-left.'
)


def _jpeg_data_url(rgb: np.ndarray) -> str:
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise PlannerError("could not encode the image for the LLM planner")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def parse_reply(text: str, scene: SceneSummary) -> Decision:
    """Strict JSON -> Decision; ValueError on anything else (markdown fences, prose, bad fields)."""
    obj = json.loads(text)
    if not isinstance(obj, dict):
        raise ValueError("the reply is not a JSON object")
    prim = obj.get("primitive")
    if prim not in ("grasp", "push"):
        raise ValueError(f"primitive: expected 'grasp' or 'push', found {prim!r}")
    target = obj.get("target")
    if target is not None and not (isinstance(target, int) and not isinstance(target, bool) and 0 <= target < len(scene.categories)):
        raise ValueError(f"target: expected null or an index in [0, {len(scene.categories)}), found {target!r}")
    end = obj.get("end_point")
    if prim == "push":
        w, h = scene.image_size
        if not (isinstance(end, list) and len(end) == 2 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in end)):
            raise ValueError(f"end_point: a push needs [u, v], found {end!r}")
        if not all(np.isfinite(end)) or not (-w <= end[0] <= 2 * w and -h <= end[1] <= 2 * h):
            raise ValueError(f"end_point {end!r} is far outside the {w}x{h} image")
        end = (float(end[0]), float(end[1]))
    else:
        end = None
    reason = obj.get("reason", "")
    return Decision(prim, end_point=end, target=target, reason=str(reason)[:500])


@dataclasses.dataclass
class LLMPlanner:
    model: str
    base_url: str
    api_key: str | None = None
    timeout: float = 30.0
    retries: int = 2
    cache_dir: Path | None = None

    @classmethod
    def from_env(cls, model: str, timeout: float = 30.0, retries: int = 2, cache_dir: str | None = None) -> LLMPlanner:
        if not model:
            raise ConfigError("--planner llm:<model> needs a model name, e.g. llm:gpt-4o")
        base = os.environ.get("OPENAI_BASE_URL", "https://api.openai.com/v1").rstrip("/")
        cache = cache_dir or os.environ.get("IGA_LLM_CACHE") or str(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "iga" / "llm")
        return cls(model, base, os.environ.get("OPENAI_API_KEY"), timeout, retries, Path(cache))

    def request_body(self, instruction: str, scene: SceneSummary, rgb: np.ndarray, start: tuple[float, float]) -> dict[str, Any]:
        objects = [
            {"index": i, "category": c, "box": [round(float(x), 1) for x in b]}
            for i, (c, b) in enumerate(zip(scene.categories, scene.boxes, strict=True))
        ]
        text = json.dumps(
            {
                "instruction": instruction,
                "image_size": list(scene.image_size),
                "objects": objects,
                "affordance_point": [round(float(start[0]), 1), round(float(start[1]), 1)],
            }
        )
        return {
            "model": self.model,
            "temperature": 0,
            "response_format": {"type": "json_object"},
            "messages": [
                {"role": "system", "content": SYSTEM_PROMPT},
                {"role": "user", "content": [{"type": "text", "text": text}, {"type": "image_url", "image_url": {"url": _jpeg_data_url(rgb)}}]},
            ],
        }

    def _post(self, body: bytes) -> str:
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(f"{self.base_url}/chat/completions", data=body, headers=headers, method="POST")
        with urllib.request.urlopen(req, timeout=self.timeout) as resp:
            payload = json.loads(resp.read().decode("utf-8"))
        try:
            return payload["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise ValueError("the response has no choices[0].message.content") from None

    def plan(self, instruction: str, scene: SceneSummary, rgb: np.ndarray, start: tuple[float, float], push_len_px: float) -> Decision:
        body = self.request_body(instruction, scene, rgb, start)
        raw = json.dumps(body, sort_keys=True).encode("utf-8")
        key = hashlib.sha256(f"{self.base_url}\n".encode() + raw).hexdigest()
        name = f"llm:{self.model}"
        cached = self._cache_get(key)
        if cached is not None:
            try:
                d = parse_reply(cached, scene)
                d.planner, d.cached = name, True
                return d
            except ValueError:
                pass  # a stale or corrupt entry: ask again
        last: str = ""
        for attempt in range(self.retries + 1):
            try:
                content = self._post(raw)
                d = parse_reply(content, scene)
                self._cache_put(key, content)
                d.planner = name
                return d
            except urllib.error.HTTPError as e:
                last = f"request failed: HTTP {e.code} {e.reason}"
            except (urllib.error.URLError, TimeoutError, OSError) as e:
                last = f"request failed: {getattr(e, 'reason', e)}"
            except (ValueError, json.JSONDecodeError) as e:
                last = f"invalid reply: {e}"
            log.warning("LLM planner %s attempt %d/%d: %s", name, attempt + 1, self.retries + 1, last)
            if attempt < self.retries:
                time.sleep(min(0.2 * 2**attempt, 2.0))
        d = rules_plan(instruction, scene, start, push_len_px)
        d.planner, d.fallback, d.fallback_reason = name, True, f"{last} (after {self.retries + 1} attempts); used rules"
        log.warning("LLM planner %s: falling back to rules: %s", name, d.fallback_reason)
        return d

    def _cache_get(self, key: str) -> str | None:
        if self.cache_dir is None:
            return None
        p = self.cache_dir / f"{key}.json"
        try:
            return json.loads(p.read_text())["content"]
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def _cache_put(self, key: str, content: str) -> None:
        if self.cache_dir is None:
            return
        from iga_jax import io

        try:
            io.atomic_write_json(self.cache_dir / f"{key}.json", {"model": self.model, "content": content})
        except OSError as e:  # a read-only cache must not stop the robot
            log.warning("LLM planner cache %s not writable: %s", self.cache_dir, e)


def make_planner(spec: str, timeout: float = 30.0, retries: int = 2, cache_dir: str | None = None):
    """'rules' -> None (use rules_plan); 'llm:<model>' -> LLMPlanner."""
    if spec == "rules":
        return None
    if spec.startswith("llm:"):
        return LLMPlanner.from_env(spec[4:], timeout=timeout, retries=retries, cache_dir=cache_dir)
    raise ConfigError(f"--planner: expected 'rules' or 'llm:<model>', found {spec!r}")
