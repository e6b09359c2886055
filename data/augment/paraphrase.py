"""Instruction paraphrases with the same meaning (paper, section III-B), and the guard that keeps
the unseen split unseen.

`templates`: an offline paraphraser. Synonym substitutions that keep the action, the object,
the part implied and the direction (pick up -> lift / grab, hand me -> give me, to the left ->
leftwards ...), and polite frames (please ..., could you ...?). `openai:<model>`: an
OpenAI-compatible chat model, one cached request per distinct instruction, strict JSON.

Every candidate, from either source, must keep the instruction's referents (the object's
category word, a push goal's category word, a word of the push direction) and must pass the
`UnseenGuard`: it may neither equal an instruction of the unseen split (the source dataset's
unseen-tagged instructions) nor contain a held-out phrasing of the grammar (data/sim/grammar.py).
Rejected candidates are counted by reason.
"""

from __future__ import annotations

import itertools
import re
from collections import Counter

import numpy as np

from iga_jax.data.sim import grammar
from iga_jax.instructions import instruction_words

# (pattern, alternatives); patterns match whole words, the first alternative-free match wins a span.
SYNONYMS: list[tuple[str, tuple[str, ...]]] = [
    (r"pick up", ("lift", "grab", "take")),
    (r"lift", ("pick up", "grab")),
    (r"grab", ("grasp", "take")),
    (r"hold", ("grip", "grasp")),
    (r"hand me", ("give me", "pass me")),
    (r"pass", ("hand",)),
    (r"push", ("slide",)),
    (r"slide", ("push",)),
    (r"move", ("push", "slide")),
    (r"carefully", ("with care", "gently")),
    (r"safely", ("with care", "in a safe way")),
    (r"next to", ("beside", "right next to")),
    (r"toward the", ("towards the", "in the direction of the")),
    (r"to the left", ("leftwards",)),
    (r"leftwards", ("to the left",)),
    (r"to the right", ("rightwards",)),
    (r"rightwards", ("to the right",)),
    (r"away from me", ("forward",)),
    (r"toward me", ("closer to me",)),
    (r"closer to me", ("toward me",)),
    (r"it is hot", ("it's hot",)),
    (r"so you can work with it", ("so you can use it",)),
    (r"to use it", ("so you can use it",)),
    (r"take the top off", ("remove the top of", "take off the top of")),
    (r"from the table", ("off the table",)),
]
FRAMES = ("{x}", "please {x}", "{x}, please", "could you {x}?", "can you {x}?", "i'd like you to {x}", "{x} now")

DIRECTION_WORDS = {"left": ("left", "leftwards"), "right": ("right", "rightwards"), "forward": ("away", "forward", "ahead", "front", "far"),
                   "backward": ("toward me", "towards me", "closer", "back", "nearer")}

PARAPHRASE_SCHEMA = {
    "type": "object", "additionalProperties": False, "required": ["paraphrases"],
    "properties": {"paraphrases": {"type": "array", "items": {"type": "string", "minLength": 3, "maxLength": 200}}},
}


def normalise(text: str) -> str:
    """The instruction's words (iga_jax.instructions), space-joined: the guard's form, looser than
    `instruction_key` on purpose (punctuation dropped) so a held-out phrasing can't leak by a comma."""
    return " ".join(instruction_words(text))


def _template_regex(tpl: str) -> re.Pattern:
    """A held-out phrasing as a pattern over normalised text, each placeholder one or more words."""
    pieces = re.split(r"\{(?:obj|dir|goal)\}", tpl)
    words = [normalise(p) for p in pieces]
    pat = r" ?[a-z0-9' ]+? ?".join(re.escape(w) for w in words)
    return re.compile(r"(?:^| )" + pat.strip() + r"(?:$| )")


class UnseenGuard:
    """Refuses any text that is, or contains, an instruction of the unseen split."""

    def __init__(self, unseen_instructions: set[str], templates: tuple[str, ...] = ()):
        self.exact = {normalise(s) for s in unseen_instructions}
        self.patterns = [_template_regex(t) for t in sorted(set(templates))]

    @classmethod
    def for_dataset(cls, ds) -> UnseenGuard:
        """The dataset's unseen-tagged instructions plus the grammar's held-out phrasings."""
        unseen = {t.instruction for sc in ds.scenes() for t in sc.tasks if t.instruction_split == "unseen"}
        return cls(unseen, tuple(sorted(grammar.all_phrasings(unseen=True))))

    def allows(self, text: str) -> bool:
        n = normalise(text)
        # Space-joined for the patterns: "please nudge the mug to the left" contains a held-out phrasing.
        return n not in self.exact and not any(p.search(n) for p in self.patterns)


def referents(instruction: str, category: str | None, goal: dict | None, goal_category: str | None) -> list[tuple[str, ...]]:
    """Word groups a paraphrase must keep (one word of each group)."""
    groups = []
    if category and category in normalise(instruction):
        groups.append((category,))
    if goal_category and goal_category in normalise(instruction):
        groups.append((goal_category,))
    if goal and goal.get("type") == "direction" and goal.get("name") in DIRECTION_WORDS:
        groups.append(DIRECTION_WORDS[goal["name"]])
    return groups


def keeps_referents(text: str, groups: list[tuple[str, ...]]) -> bool:
    n = f" {normalise(text)} "
    return all(any(f" {w} " in n or (" " in w and w in n) for w in g) for g in groups)


def template_candidates(instruction: str) -> list[str]:
    """Every synonym/frame variant of an instruction (the instruction itself excluded), in a fixed order."""
    base = normalise(instruction)
    spans = []
    taken = np.zeros(len(base) + 1, bool)
    for pat, alts in SYNONYMS:
        for m in re.finditer(rf"(?<![a-z']){pat}(?![a-z'])", base):
            if not taken[m.start() : m.end()].any():
                taken[m.start() : m.end()] = True
                spans.append((m.start(), m.end(), (m.group(0), *alts)))
    spans.sort()
    out = []
    for choice in itertools.product(*[s[2] for s in spans]):
        text, last = [], 0
        for (a, b, _), c in zip(spans, choice, strict=True):
            text += [base[last:a], c]
            last = b
        core = "".join([*text, base[last:]])
        for f in FRAMES:
            out.append(f.format(x=core))
    return [c for c in dict.fromkeys(out) if normalise(c) != base]


def select(cands: list[str], m: int, original: str, groups: list[tuple[str, ...]], guard: UnseenGuard, rng: np.random.Generator | None,
           counts: Counter) -> list[str]:
    """Up to m candidates that keep the referents and pass the guard (drawn with rng, else in order)."""
    order = list(rng.permutation(len(cands))) if rng is not None else range(len(cands))
    picked, seen = [], {normalise(original)}
    for i in order:
        c = cands[int(i)].strip()
        n = normalise(c)
        if not n or n in seen:
            counts["duplicate"] += 1
            continue
        if not keeps_referents(c, groups):
            counts["lost_referent"] += 1
            continue
        if not guard.allows(c):
            counts["unseen_split"] += 1
            continue
        seen.add(n)
        picked.append(c)
        if len(picked) == m:
            break
    return picked


def llm_messages(instruction: str, m: int) -> list[dict]:
    return [
        {"role": "system", "content": "You paraphrase instructions given to a robot arm. A paraphrase must mean exactly the same: "
                                      "the same object, the same part to touch, the same action and the same direction or goal."},
        {"role": "user", "content": f"Instruction: \"{instruction}\". Write {m} different paraphrases, each a single short sentence. "
                                    f"Answer with only a JSON object {{\"paraphrases\": [{m} strings]}}."},
    ]


def llm_candidates(chat, instruction: str, m: int, seed: int) -> tuple[list[str], dict]:
    reply = chat.ask(llm_messages(instruction, m), PARAPHRASE_SCHEMA, seed=seed, schema_name="paraphrases")
    prov = {"llm": chat.model, "cache_key": reply.key, "model_returned": reply.model, "system_fingerprint": reply.system_fingerprint}
    if reply.value is None:
        return [], {**prov, "error": reply.error}
    return [str(p) for p in reply.value["paraphrases"]], prov
