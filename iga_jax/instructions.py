"""What makes two instructions the same: `instruction_key`, the one definition.

The cache's text table, the bundle's instruction table, the robot's lookup and the unseen-split
guard all ask "is this the instruction I already have?"; they ask it through this function, so an
instruction that differs only in case or spacing is one embedding at training time and at deploy
time alike. numpy-free and jax-free: the robot side imports it.
"""

from __future__ import annotations

import re

_WORD = re.compile(r"[a-z0-9']+")


def instruction_key(text: str) -> str:
    """The identity of an instruction: lower case, runs of white space collapsed to one space."""
    return " ".join(str(text).lower().split())


def instruction_words(text: str) -> list[str]:
    """The words of an instruction's key (letters, digits, apostrophes; punctuation dropped).

    For matching phrasings and parsing, not identity: the unseen-split guard compares these so a
    held-out phrasing with a different comma still counts as held out."""
    return _WORD.findall(instruction_key(text))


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
