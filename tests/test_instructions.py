"""One definition of "the same instruction", and the places that must agree on it."""

from __future__ import annotations

import numpy as np
import pytest

from iga_jax.errors import BundleError, ExportError, InstructionError
from iga_jax.instructions import instruction_key, instruction_words, unique_instructions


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


def test_unseen_guard_compares_words():
    from iga_jax.data.augment.paraphrase import UnseenGuard

    g = UnseenGuard({"Grasp the mug by the handle"})
    assert not g.allows("grasp the mug, by the handle!")
    assert g.allows("grasp the mug by the rim")
