"""The PyBullet tabletop scene generator (pybullet is imported only when a scene is built)."""

from iga_jax.data.sim.scene import LiveScene, SceneConfig, reload_scene
from iga_jax.data.sim.synth import EVAL_SEEDS, draw_name, eval_scene, synthesize

__all__ = ["EVAL_SEEDS", "draw_name", "LiveScene", "SceneConfig", "eval_scene", "reload_scene", "synthesize"]
