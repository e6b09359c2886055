"""What makes two instructions the same: `instruction_key`, the one definition.

The cache's text table, the bundle's instruction table, the robot's lookup and the unseen-split
guard all ask "is this the instruction I already have?"; they ask it through this function, so an
instruction that differs only in case or spacing is one embedding at training time and at deploy
time alike. numpy-free and jax-free: the robot side imports it.
"""

from __future__ import annotations

import re

_WORD = re.compile(r"[a-z0-9']+")

# The intent grammar's words, shared by the rules planner (iga_jax.deploy.planner) and
# `affordance_text`: one parse of "push X toward Y" for the planner that reads the goal and the
# decoder that must not.
PUSH_VERBS = ("push", "pushing", "slide", "shove", "nudge", "move", "shift")
GRASP_VERBS = ("pick", "grab", "grasp", "take", "lift", "hold", "get", "pass", "hand", "fetch", "carry")
# Image-frame directions (u right, v down). "Forward" is away from the camera as seen in the image.
DIRECTIONS: dict[str, tuple[float, float]] = {
    "left": (-1.0, 0.0),
    "leftwards": (-1.0, 0.0),
    "right": (1.0, 0.0),
    "rightwards": (1.0, 0.0),
    "up": (0.0, -1.0),
    "forward": (0.0, -1.0),
    "forwards": (0.0, -1.0),
    "away": (0.0, -1.0),
    "ahead": (0.0, -1.0),
    "down": (0.0, 1.0),
    "back": (0.0, 1.0),
    "backward": (0.0, 1.0),
    "backwards": (0.0, 1.0),
    "closer": (0.0, 1.0),
}
# A push's goal clause: "toward the bowl", "next to the pan", "over by the mug" (group 1: the goal).
GOAL_CLAUSE = re.compile(
    r"\b(?:toward|towards|to|(?:right )?next to|near|at|into|against|by|beside|alongside|in the direction of)\s+(?:the\s+|a\s+|an\s+)?(.+)$"
)
# "toward me", "closer to me": the speaker stands at the camera, so it is the direction word "closer".
TO_ME = re.compile(r"\b(?:closer\s+)?(?:toward|towards|to)\s+me\b")
# "... closer to the bowl by pushing": the manner after the goal names the push, not a place.
_BY_PUSHING = re.compile(r"\s+by\s+(?:" + "|".join(PUSH_VERBS) + r")\b.*$")


def instruction_key(text: str) -> str:
    """The identity of an instruction: lower case, runs of white space collapsed to one space."""
    return " ".join(str(text).lower().split())


def instruction_words(text: str) -> list[str]:
    """The words of an instruction's key (letters, digits, apostrophes; punctuation dropped).

    For matching phrasings and parsing, not identity: the unseen-split guard compares these so a
    held-out phrasing with a different comma still counts as held out."""
    return _WORD.findall(instruction_key(text))


def plain_words(text: str) -> list[str]:
    """The lower-case letter runs of `text`: the intent grammar's tokens (digits and apostrophes split)."""
    return re.findall(r"[a-z]+", str(text).lower())


def plain_text(text: str) -> str:
    """`plain_words` joined, with "toward me" / "closer to me" as the direction word "closer"."""
    return TO_ME.sub("closer", " ".join(plain_words(text)))


def goal_clause(low: str) -> re.Match | None:
    """The goal clause of a push instruction's `plain_text`, looked for after its first push verb
    ("I'd like you to slide the mug next to the brush": not "to slide ..."), else anywhere (in
    "bring the mug closer to the bowl by pushing" the verb comes last). None without one."""
    words = low.split()
    verb = next((i for i, w in enumerate(words) if w in PUSH_VERBS), None)
    if verb is None:
        return None
    m = GOAL_CLAUSE.search(low, len(" ".join(words[: verb + 1])))
    return m or GOAL_CLAUSE.search(low)


# Words that start a qualifier of the goal: "the bowl *on* the left", "the mug *by* the sink".
_QUALIFIERS = frozenset({"on", "in", "at", "of", "near", "by", "beside", "next", "with", "from", "behind", "that", "which"})


def goal_is_direction(phrase: str) -> bool:
    """Whether a goal clause's phrase (`goal_clause(...).group(1)`) names a direction rather than a
    place: a direction word before any qualifier. "left", "far left", "left of the bowl" are
    directions; "bowl on the left" is the bowl (which stands on the left), a place. The rules
    planner and `affordance_text` both decide with this, so the decoder drops exactly the goal the
    planner aims at (before, "push the mug toward the bowl on the left" was a place goal to the
    planner and a direction to the decoder, which then read "bowl" as a candidate target)."""
    for w in phrase.split():
        if w in _QUALIFIERS:
            return False
        if w in DIRECTIONS:
            return True
    return False


def _place_goal(text: str) -> tuple[str, re.Match] | None:
    """(plain_text, its goal clause) when the clause names a place; None for no clause, or a
    direction ("to the left": goal_is_direction)."""
    low = plain_text(text)
    m = goal_clause(low)
    if m is None or goal_is_direction(m.group(1)):
        return None
    return low, m


def push_goal(text: str) -> str | None:
    """The goal phrase of a push instruction ("bowl" in "move the mug toward the bowl"), None when
    it has none (not a push, a direction word instead, or "toward me")."""
    found = _place_goal(text)
    return None if found is None else _BY_PUSHING.sub("", found[1].group(1))


def affordance_text(text: str) -> str:
    """The text the affordance decoder reads: the instruction, without a push's goal clause.

    "move the kettle toward the bowl" and "move the bowl toward the kettle" are one sentence vector
    to a mean-pooled encoder (MiniLM cosine 0.99), so a decoder conditioned on it cannot tell the
    object to push from its goal (docs/BENCHMARKS.md: the goal was the commonest wrong object in
    closed loop). The goal is the planner's to read (it turns it into the push's end point); the
    decoder is told only what to act on: "move the kettle", "bring the pan closer by pushing".
    Instructions without a goal clause are returned unchanged.
    """
    found = _place_goal(text)
    if found is None:
        return text
    low, m = found
    tail = _BY_PUSHING.search(low[m.start() :])
    return " ".join((low[: m.start()] + (tail.group(0) if tail else "")).split())


PUSH_GOAL_MODES = ("drop", "keep")  # encoders.push_goal: what the decoder's text keeps of a push's goal clause


def decoder_text(text: str, push_goal_mode: str) -> str:
    """The text a decoder trained with `push_goal_mode` reads for `text` (drop: `affordance_text`)."""
    if push_goal_mode not in PUSH_GOAL_MODES:
        raise ValueError(f"push_goal: expected one of {'|'.join(PUSH_GOAL_MODES)}, found {push_goal_mode!r}")
    return affordance_text(text) if push_goal_mode == "drop" else text


def push_goal_mode(fingerprint: dict | None) -> str:
    """The push_goal mode a text-encoder fingerprint records (fingerprints that predate it: keep)."""
    return ((fingerprint or {}).get("preprocessing") or {}).get("push_goal", "keep")


def unique_instructions(items: list[str], where: str, error: type[Exception] = ValueError) -> list[str]:
    """`items` with blank entries dropped and exact repeats (by key) kept once; two *different*
    spellings of one key are refused with a one-line error, because one embedding row would have to
    stand for both."""
    out: dict[str, str] = {}
    for s in items:
        if not str(s).strip():
            continue
        k = instruction_key(s)
        if k in out and out[k] != s:
            raise error(f"{where}: {out[k]!r} and {s!r} are the same instruction (key {k!r}); keep one of them")
        out.setdefault(k, s)
    return list(out.values())


# The parts the scene generator's objects are made of (data/sim/objects.py; a test keeps the two in
# step). A part named in an instruction is shown as parsed; most instructions name none ("pick up the
# hot mug": the model's map, not the text, says it is the handle).
PART_WORDS = frozenset({"handle", "handles", "body", "spout", "lid", "cap", "blade", "blades", "head", "bristles", "rim"})
_FILLER = frozenset({"up", "the", "a", "an", "me", "us", "its", "it", "of", "please", "you", "could", "can", "would"})
_PHRASE_END = frozenset({"with", "by", "so", "to", "toward", "towards", "from", "for", "without", "as", "and", "carefully",
                         "safely", "off", "over", "into", "on", "at", "near", "next", "a", "bit", "it", "is", "but"})


def parse_instruction(text: str) -> dict:
    """What the intent grammar reads in an instruction, for showing it to a person (the page of
    `iga serve`): intent (grasp | push) and its verb, the target phrase, the part if one is named,
    and a push's goal phrase or direction word. Display only: the controller acts on the map and
    the planner's own decision, which the action records."""
    words = TO_ME.sub("closer", " ".join(re.findall(r"[a-z0-9]+", str(text).lower()))).split()
    verbs = [i for i, w in enumerate(words) if w in PUSH_VERBS]
    push = bool(verbs)
    if not push:
        verbs = [i for i, w in enumerate(words) if w in GRASP_VERBS]
    # Without a grammar verb ("open the bottle") the first word is the imperative.
    verb = verbs[0] if verbs else 0
    goal = push_goal(text) if push else None
    target = _noun_phrase(words[verb + 1 :]) or _noun_phrase(words[1:])  # "bring the pan closer ... by pushing"
    return {
        "intent": "push" if push else "grasp",
        "verb": words[verb] if words else None,
        "target": target,
        "part": next((w for w in words if w in PART_WORDS), None),
        "goal": goal,
        "direction": next((w for w in reversed(words) if w in DIRECTIONS), None) if push and goal is None else None,
    }


def _noun_phrase(words: list[str]) -> str | None:
    """The first run of words that are not fillers, part names, directions or clause starters."""
    out: list[str] = []
    for w in words:
        if w in _PHRASE_END or w in DIRECTIONS or w in PART_WORDS or w in PUSH_VERBS or (w in _FILLER and not out):
            if out:
                break
            continue
        out.append(w)
    return " ".join(out) or None
