"""One definition of "the same instruction", and the places that must agree on it."""

from __future__ import annotations

import numpy as np
import pytest

from iga_jax.errors import BundleError, EncoderError, ExportError, InstructionError
from iga_jax.instructions import (
    affordance_text,
    decoder_text,
    instruction_key,
    instruction_words,
    push_goal,
    push_goal_mode,
    unique_instructions,
)


def test_key_folds_case_and_spacing_only():
    assert instruction_key("  Grasp   the\tMUG ") == "grasp the mug"
    assert instruction_key("grasp the mug.") != instruction_key("grasp the mug")  # punctuation is content
    assert instruction_words("Push the cup, left!") == ["push", "the", "cup", "left"]


def test_unique_refuses_two_spellings_of_one_key():
    assert unique_instructions(["grasp the mug", "grasp the mug", "", "push it"], "x") == ["grasp the mug", "push it"]
    with pytest.raises(ExportError, match="'Grasp the mug' and 'grasp the mug' are the same instruction"):
        unique_instructions(["Grasp the mug", "grasp the mug"], "x", ExportError)


def test_export_instruction_file_refuses_collisions(tmp_path):
    from iga_jax.export.bundle import read_instructions

    f = tmp_path / "i.txt"
    f.write_text("grasp  the mug\ngrasp the mug\npush the cup\n")
    assert read_instructions(str(f)) == ["grasp the mug", "push the cup"]
    f.write_text("Grasp the mug\ngrasp the mug\n")
    with pytest.raises(ExportError, match=f"--instructions {f}: 'Grasp the mug' and 'grasp the mug'"):
        read_instructions(str(f))


def _table(path, names):
    np.savez(path, instructions=np.asarray(names, dtype=np.str_), embeddings=np.eye(len(names), 4, dtype=np.float32))


def test_robot_lookup_uses_the_key_and_refuses_a_colliding_table(tmp_path):
    from iga_jax.deploy.runtime import TextTable

    _table(tmp_path / "t.npz", ["grasp the mug", "push the cup"])
    t = TextTable(tmp_path / "t.npz")
    assert np.array_equal(t("  GRASP the   mug"), np.eye(2, 4, dtype=np.float32)[:1])
    with pytest.raises(InstructionError, match="nearest"):
        t("grasp the kettle")
    _table(tmp_path / "bad.npz", ["grasp the mug", "Grasp the mug"])
    with pytest.raises(BundleError, match="rows 0 'grasp the mug' and 1 'Grasp the mug' are the same instruction"):
        TextTable(tmp_path / "bad.npz")


def test_a_goal_free_table_finds_a_push_toward_any_goal(tmp_path):
    """A table embedded without push goals (text.push_goal=drop) answers "move the mug toward the box"
    with the row of "move the mug toward the bowl": both are "move the mug" to the decoder."""
    from iga_jax.deploy.runtime import TextTable

    _table(tmp_path / "t.npz", ["move the mug toward the bowl", "pick up the mug"])
    drop, keep = TextTable(tmp_path / "t.npz", "drop"), TextTable(tmp_path / "t.npz")
    assert np.array_equal(drop("Move the mug towards the box"), np.eye(2, 4, dtype=np.float32)[:1])
    assert np.array_equal(drop("move the mug"), np.eye(2, 4, dtype=np.float32)[:1])
    with pytest.raises(InstructionError, match="not in this bundle's table"):
        keep("move the mug toward the box")  # a table of whole sentences has no row for another goal
    with pytest.raises(InstructionError, match="not in this bundle's table"):
        drop("move the cup toward the bowl")  # another object to push is another instruction


def test_unseen_guard_compares_words():
    from iga_jax.data.augment.paraphrase import UnseenGuard

    g = UnseenGuard({"Grasp the mug by the handle"})
    assert not g.allows("grasp the mug, by the handle!")
    assert g.allows("grasp the mug by the rim")


def test_affordance_text_drops_a_push_goal_and_nothing_else():
    """Every phrasing of the scene grammar, seen and held out, both ways round: the object to push
    stays, its goal goes; instructions without a goal object are what they were."""
    from iga_jax.data.sim import grammar

    for intent in grammar.INTENTS.values():
        for tpl in intent.seen + intent.unseen:
            for obj, goal in (("kettle", "bowl"), ("bowl", "kettle")):
                for where in ("to the left", "toward me", "away from me", "rightwards"):
                    s = tpl.format(obj=obj, goal=goal, dir=where)
                    words = affordance_text(s).split()
                    if intent.goal == "object":
                        assert obj in words and goal not in words, s
                        assert push_goal(s) == goal, s
                    else:
                        assert affordance_text(s) == s and push_goal(s) is None, s
    # The two roles, which a mean-pooled sentence vector cannot tell apart, are two texts.
    assert affordance_text("move the kettle toward the bowl") == "move the kettle"
    assert affordance_text("move the bowl toward the kettle") == "move the bowl"
    assert affordance_text("bring the mug closer to the bowl by pushing") == "bring the mug closer by pushing"
    # The paraphraser's forms: the clause is looked for after the verb ("you to slide" is no goal).
    assert affordance_text("I'd like you to slide the mug right next to the brush") == "i d like you to slide the mug"
    assert affordance_text("Can you slide the cup in the direction of the kettle?") == "can you slide the cup"
    assert affordance_text("push the cup beside the hammer now") == "push the cup"
    # Directions and grasps keep every word, spelling included.
    for s in ("push the mug to the left", "Push the mug closer to me!", "hold the kettle to pour tea", "pass the knife to me carefully"):
        assert affordance_text(s) == s


def test_decoder_text_modes_and_old_fingerprints():
    assert decoder_text("move the mug toward the bowl", "drop") == "move the mug"
    assert decoder_text("move the mug toward the bowl", "keep") == "move the mug toward the bowl"
    with pytest.raises(ValueError, match="push_goal: expected one of drop|keep, found 'both'"):
        decoder_text("push the mug", "both")
    assert push_goal_mode({"name": "minilm", "preprocessing": {"pooling": "mean"}}) == "keep"  # caches before the field
    assert push_goal_mode({"preprocessing": {"push_goal": "drop"}}) == "drop"


def test_decoder_text_encoder_embeds_the_decoders_text_and_says_so_in_its_fingerprint():
    from iga_jax.encoders import DecoderText, load_text

    class Inner:
        spec, dim = "minilm", 3
        fingerprint = {"name": "minilm", "weights_sha256": "ab", "preprocessing": {"pooling": "mean"}}

        def encode(self, texts):
            self.seen = list(texts)
            return np.arange(3 * len(texts), dtype=np.float32).reshape(len(texts), 3)

    inner = Inner()
    enc = DecoderText(inner)
    out = enc.encode(["move the kettle toward the bowl", "pick up the mug"])
    assert inner.seen == ["move the kettle", "pick up the mug"] and out.shape == (2, 3)
    assert enc.fingerprint["preprocessing"] == {"pooling": "mean", "push_goal": "drop"}
    assert inner.fingerprint["preprocessing"] == {"pooling": "mean"}  # the wrapped encoder's own is untouched
    assert enc.fingerprint != inner.fingerprint  # so a cache of one is refused for a run of the other
    with pytest.raises(EncoderError, match="encoders.push_goal: expected one of drop|keep, found 'no'"):
        load_text("minilm", push_goal="no")


def test_bundle_text_push_goal_is_checked():
    from iga_jax.bundle import text_push_goal

    assert text_push_goal({"kind": "onnx"}) == "keep"  # bundles that predate the field
    assert text_push_goal({"kind": "onnx", "push_goal": "drop"}) == "drop"
    with pytest.raises(BundleError, match="text.push_goal: expected one of drop|keep, found 'maybe'"):
        text_push_goal({"kind": "onnx", "push_goal": "maybe"})
