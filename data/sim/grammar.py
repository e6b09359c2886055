"""The instruction grammar: (category, intent) -> (part, action, goal), with several phrasings.

Each intent has seen phrasings (used in training scenes) and held-out phrasings (only in the
unseen-instruction split). Phrasings of different intents and splits start with different
words, so no held-out instruction string can equal a training one; a test checks this on the
generated data as well.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Directions in the robot base frame: the robot stands at the origin facing +x, so "left" is +y.
# The camera looks from behind the robot, so image left is the robot's left.
DIRECTIONS: dict[str, tuple[tuple[float, float, float], tuple[str, ...]]] = {
    "left": ((0.0, 1.0, 0.0), ("to the left", "leftwards")),
    "right": ((0.0, -1.0, 0.0), ("to the right", "rightwards")),
    "forward": ((1.0, 0.0, 0.0), ("away from me", "forward")),
    "backward": ((-1.0, 0.0, 0.0), ("toward me", "closer to me")),
}


@dataclasses.dataclass(frozen=True)
class Intent:
    name: str
    action: str  # grasp | push
    goal: str | None  # None | "direction" | "object"
    seen: tuple[str, ...]
    unseen: tuple[str, ...]


INTENTS: dict[str, Intent] = {
    i.name: i
    for i in [
        Intent("carry_hot", "grasp", None,
               ("pick up the {obj} with hot coffee", "lift the {obj}, it is hot", "grab the hot {obj} safely"),
               ("I need the {obj}, but careful, it's scalding", "bring over the {obj} without burning yourself")),
        Intent("pour", "grasp", None,
               ("pour water from the {obj}", "hold the {obj} to pour tea"),
               ("serve a drink with the {obj}", "could you tip the {obj} over a cup")),
        Intent("handover_safe", "grasp", None,
               ("hand me the {obj} safely", "pass the {obj} to me carefully"),
               ("give me the {obj} without hurting me", "offer me the {obj} the safe way")),
        Intent("use_tool", "grasp", None,
               ("pick up the {obj} to use it", "grab the {obj} so you can work with it", "hold the {obj} ready for use"),
               ("get a working grip on the {obj}", "take hold of the {obj} as if using it")),
        Intent("open", "grasp", None,
               ("open the {obj}", "take the top off the {obj}"),
               ("uncover the {obj}", "remove what closes the {obj}")),
        Intent("pick_body", "grasp", None,
               ("pick up the {obj}", "lift the {obj} from the table"),
               ("raise the {obj} off the surface", "collect the {obj} for me")),
        Intent("push_dir", "push", "direction",
               ("push the {obj} {dir}", "slide the {obj} {dir}", "move the {obj} {dir}"),
               ("nudge the {obj} {dir}", "shove the {obj} a bit {dir}")),
        Intent("push_toward", "push", "object",
               ("move the {obj} toward the {goal}", "push the {obj} next to the {goal}"),
               ("bring the {obj} closer to the {goal} by pushing", "shift the {obj} over by the {goal}")),
    ]
}

# category -> {intent: part}. Only intents listed here are generated for that category.
CATEGORY_INTENTS: dict[str, dict[str, str]] = {
    "mug": {"carry_hot": "handle", "push_dir": "body", "push_toward": "body"},
    "cup": {"carry_hot": "handle", "push_dir": "body", "push_toward": "body"},
    "kettle": {"pour": "handle", "carry_hot": "handle", "push_dir": "body", "push_toward": "body"},
    "teapot": {"pour": "handle", "carry_hot": "handle", "push_dir": "body", "push_toward": "body"},
    "pan": {"carry_hot": "handle", "push_dir": "pan", "push_toward": "pan"},
    "knife": {"handover_safe": "handle", "use_tool": "handle", "push_dir": "blade"},
    "spatula": {"use_tool": "handle", "push_dir": "head"},
    "ladle": {"use_tool": "handle", "push_dir": "head"},
    "hammer": {"use_tool": "handle", "push_dir": "head", "push_toward": "head"},
    "bottle": {"open": "cap", "pick_body": "body", "push_dir": "body"},
    "scissors": {"use_tool": "handles", "handover_safe": "blades", "push_dir": "blades"},
    "brush": {"use_tool": "handle", "push_dir": "bristles"},
    "box": {"open": "lid", "push_dir": "body", "push_toward": "body"},
    "bowl": {"pick_body": "rim", "push_dir": "body", "push_toward": "body"},
}


def templates(intent: str, unseen: bool) -> tuple[str, ...]:
    i = INTENTS[intent]
    return i.unseen if unseen else i.seen


def all_phrasings(unseen: bool) -> set[str]:
    return {t for i in INTENTS.values() for t in (i.unseen if unseen else i.seen)}


@dataclasses.dataclass(frozen=True)
class Instruction:
    text: str
    intent: str
    part: str
    action: str
    template: str
    direction: str | None = None  # for push_dir
    goal_object: int | None = None  # for push_toward: the instance id of the goal object


def instruct(rng: np.random.Generator, category: str, intent: str, unseen: bool, *, goal_category: str | None = None, goal_object: int | None = None) -> Instruction:
    """One instruction for (category, intent), phrasing drawn from the seen or held-out set."""
    i = INTENTS[intent]
    part = CATEGORY_INTENTS[category][intent]
    tpl = templates(intent, unseen)[int(rng.integers(len(templates(intent, unseen))))]
    direction = None
    fill = {"obj": category}
    if i.goal == "direction":
        direction = list(DIRECTIONS)[int(rng.integers(len(DIRECTIONS)))]
        words = DIRECTIONS[direction][1]
        fill["dir"] = words[int(rng.integers(len(words)))]
    elif i.goal == "object":
        if goal_category is None:
            raise ValueError(f"intent {intent} needs a goal object")
        fill["goal"] = goal_category
    return Instruction(tpl.format(**fill), intent, part, i.action, tpl, direction, goal_object)
