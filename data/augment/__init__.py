"""Augmentation (issue 5): label-exact rotations, prompt-driven restyles, instruction paraphrases."""

from data.augment.pipeline import Options, augment

__all__ = ["Options", "augment"]
