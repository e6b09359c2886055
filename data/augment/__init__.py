"""Augmentation: label-exact rotations, prompt-driven restyles, instruction paraphrases."""

from data.augment.pipeline import Options, augment

__all__ = ["Options", "augment"]
