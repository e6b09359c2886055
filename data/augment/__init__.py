"""Augmentation: label-exact rotations, prompt-driven restyles, instruction paraphrases."""

from iga_jax.data.augment.pipeline import Options, augment

__all__ = ["Options", "augment"]
