"""Fresh draws of the evaluation scenes (`--eval-seed S`): reproducible, different, same recipe."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import iga

pytest.importorskip("pybullet")

from iga_jax.data.sim import (
    eval_scene,  # noqa: E402
    grammar,  # noqa: E402
)
from iga_jax.data.sim.synth import EVAL_SEEDS, EVAL_TARGETS  # noqa: E402


def _draw(k, seed):
    sc, images, spec = eval_scene(k, tasks=6, width=160, height=120, eval_seed=seed)
    return sc, images, spec


def _key(sc):
    return [(o["model"], o["category"]) for o in sc["objects"]], [t["instruction"] for t in sc["tasks"]]


@pytest.mark.parametrize("k", [2, 5])
def test_same_seed_same_scene_other_seed_other_scene(k):
    a, ia, sa = _draw(k, 11)
    b, ib, sb = _draw(k, 11)
    assert json.dumps(sa, sort_keys=True) == json.dumps(sb, sort_keys=True) and ia["rgb.png"] == ib["rgb.png"]
    c, ic, _ = _draw(k, 12)
    paper, ip, _ = _draw(k, None)
    assert ic["rgb.png"] != ia["rgb.png"] and ip["rgb.png"] not in (ia["rgb.png"], ic["rgb.png"])
    assert _key(c) != _key(a) and _key(paper) != _key(a)
    assert a["source"]["eval_seed"] == 11 and paper["source"]["eval_seed"] is None and paper["source"]["seed"] == EVAL_SEEDS[k]


def test_paper_scenes_are_unchanged_without_a_draw():
    # The paper scene is generated from its fixed seed alone, as before fresh draws existed.
    import dataclasses

    from iga_jax.data.sim import scene as scene_lib

    sc, images, spec = eval_scene(1, tasks=6, width=160, height=120)
    cfg = dataclasses.replace(scene_lib.SceneConfig(width=160, height=120), targets=EVAL_TARGETS)
    sc2, images2, _ = scene_lib.generate("eval-1", "test", np.random.default_rng(EVAL_SEEDS[1]), cfg, unseen_objects=False,
                                         unseen_instructions=False, n_tasks=6)
    assert images["rgb.png"] == images2["rgb.png"] and sc["tasks"] == sc2["tasks"]


@pytest.mark.parametrize("seed", [0, 3])
def test_draws_keep_the_recipe_and_the_splits(seed):
    for k in (1, 4):
        sc, _, spec = _draw(k, seed)
        unseen = k >= 4
        labelled = [o for o in sc["objects"] if o["category"] not in ("cube", "random_urdf")]
        assert EVAL_TARGETS[0] - 1 <= len(labelled) <= EVAL_TARGETS[1]  # 5-6 targets drawn (one may fall off the table)
        assert {o["split"] for o in labelled} == {"unseen" if unseen else "seen"}
        assert any(b.get("distractor") for b in spec["bodies"])  # the same clutter
        phrasings = grammar.all_phrasings(unseen)
        for t in sc["tasks"]:
            assert t["split"] == {"object": "unseen" if unseen else "seen", "instruction": "unseen" if unseen else "seen"}
            assert t["template"] in phrasings
            assert grammar.CATEGORY_INTENTS[next(o["category"] for o in sc["objects"] if o["id"] == t["target"])][t["intent"]] == t["part"]


def test_eval_seed_needs_eval_scenes(tmp_path):
    r = iga("data", "synth", "--out", str(tmp_path / "d"), "--scenes", "1", "--eval-seed", "3", timeout=120)
    assert r.returncode != 0 and "--eval-scenes" in r.stderr and "Traceback" not in r.stderr
