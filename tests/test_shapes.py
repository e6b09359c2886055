"""Procedural model variation (`iga data synth --shapes varied`): the varied training models spread
over their category's span, stay away from every held-out model, are deterministic per seed, and
are still sound objects (resting at z = 0, plausible inertials, graspable where the table's are)."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from iga_jax.data.sim import grammar, objects

JITTER = 0.12  # scene.SceneConfig().scale_jitter; checked below where the scene module is importable
SEEN_CATEGORIES = sorted({m.category for m in objects.models(unseen=False)})


def _variants(category: str, n: int, seed: int = 0) -> list[objects.Model]:
    base = objects.models(unseen=False, category=category)[0]
    srng = np.random.default_rng(seed)
    return [objects.vary(base, srng, JITTER) for _ in range(n)]


def test_shape_distance_sees_through_scale_and_not_through_a_discrete_choice():
    keys = objects.table_params("scissors")
    office, kitchen = (objects.full_params(objects.MODELS[n]) for n in ("scissors_office", "scissors_kitchen"))
    # The kitchen scissors are the office pair scaled by 1.2: inside the scenes' scale jitter, one shape.
    assert objects.shape_distance(office, kitchen, keys, JITTER) == pytest.approx(0.0, abs=1e-9)
    # Without jitter the same pair is log(1.2) apart; one parameter 10% off with the rest equal is log(1.1)/2.
    assert objects.shape_distance(office, kitchen, keys, 0.0) == pytest.approx(math.log(1.2))
    longer = {**office, "blade_len": office["blade_len"] * 1.1}
    assert objects.shape_distance(longer, office, keys, JITTER) == pytest.approx(math.log(1.1) / 2)
    mug, square = objects.full_params(objects.MODELS["mug_classic"]), objects.full_params(objects.MODELS["mug_square"])
    assert objects.shape_distance(mug, {**mug, "square": True}, objects.table_params("mug"), JITTER) == math.inf
    assert objects.shape_distance(mug, square, objects.table_params("mug"), JITTER) == math.inf


@pytest.mark.parametrize("category", SEEN_CATEGORIES)
def test_varied_models_spread_over_the_span_and_stay_away_from_every_held_out_model(category):
    keys = objects.table_params(category)
    held = [objects.full_params(m) for m in objects.models(unseen=True, category=category)]
    seen = [objects.full_params(m) for m in objects.models(unseen=False, category=category)]
    ranges = objects.variation_ranges(category)
    vs = _variants(category, 150)
    for v in vs:
        assert v.category == category and not v.unseen and v.name in objects.MODELS
        assert v.category not in {"teapot", "ladle"}
        assert set(v.params) == set(seen[0])
        for h in held:
            assert objects.shape_distance(v.params, h, keys, JITTER) >= objects.HELD_OUT_MARGIN, (v.params, h)
        for k, x in v.params.items():
            if isinstance(x, float):
                assert ranges[k][0] - 1e-5 <= x <= ranges[k][1] + 1e-5, (k, x, ranges[k])
            else:  # handle kind, square body, ...: only what the category's training models use
                assert x in {p[k] for p in seen}, (k, x)
    # Real variation: every continuous parameter takes many values and covers most of its range
    # (a `vary` that returned the base model, or one value, fails here).
    for k, (lo, hi) in ranges.items():
        vals = np.array([v.params[k] for v in vs])
        assert len(set(vals.tolist())) > 100, k
        assert vals.max() - vals.min() > 0.8 * (hi - lo), (k, vals.min(), vals.max(), lo, hi)
    for k in (k for k, x in seen[0].items() if not isinstance(x, float)):
        assert {v.params[k] for v in vs} == {p[k] for p in seen}, k  # every discrete option occurs
    # The span is the training models', widened by SPAN_WIDEN each way: it holds every one of them.
    for p in seen:
        for k in keys:
            assert ranges[k][0] <= p[k] <= ranges[k][1] or k in objects.PARAM_CAPS.get(category, {}), (k, p[k])


def test_variation_never_touches_held_out_models_or_categories():
    for m in objects.models(unseen=True):
        with pytest.raises(ValueError, match="held-out"):
            objects.vary(m, np.random.default_rng(0), JITTER)
    for cat in ("teapot", "ladle"):
        with pytest.raises(ValueError, match="held-out category"):
            objects.variation_ranges(cat)


def test_a_margin_no_draw_can_keep_gives_the_base_model_back(monkeypatch):
    # The margin is enforced by rejection: make it unreachable and every draw is rejected.
    monkeypatch.setattr(objects, "HELD_OUT_MARGIN", 10.0)
    # The cups have a held-out model (cup_espresso, a C handle): only D-handled draws are infinitely
    # far from it and pass; a C-handled cup never does, and after MAX_DRAWS the base model comes back.
    base = objects.MODELS["cup_small"]
    srng = np.random.default_rng(0)
    vs = [objects.vary(base, srng, JITTER) for _ in range(30)]
    assert all(v == base or v.params["shape"] == "D" for v in vs)
    assert any(v != base for v in vs)
    monkeypatch.setattr(objects, "models", lambda unseen=None, category=None: [m for m in objects.MODELS.values() if m.category == category and (unseen is None or m.unseen == unseen) and m.params.get("shape", "C") == "C"])
    assert objects.vary(base, np.random.default_rng(0), JITTER) == base  # only C-handled cups left: every draw rejected
    # A category whose held-out model differs in a discrete choice (the square mug) rejects nothing.
    assert objects.vary(objects.MODELS["mug_classic"], np.random.default_rng(0), JITTER) != objects.MODELS["mug_classic"]


def test_same_seed_same_variants_other_seed_other_ones():
    a = [v.params for v in _variants("kettle", 10, seed=3)]
    b = [v.params for v in _variants("kettle", 10, seed=3)]
    c = [v.params for v in _variants("kettle", 10, seed=4)]
    assert a == b and a != c
    assert json.loads(json.dumps(a)) == a  # the parameters travel in sim.json as they are


@pytest.mark.parametrize("category", SEEN_CATEGORIES)
def test_every_varied_model_is_a_sound_object(category):
    for v in _variants(category, 40, seed=1):
        for s in (1 - JITTER, 1 + JITTER):
            parts = objects.lift(v.parts(s))
            solid = [p for _, prims in parts for p in prims if p.collide]
            assert min(float(p.points()[:, 2].min()) for p in solid) == pytest.approx(0.0, abs=1e-9)  # rests on the table
            assert [n for n, _ in parts] == objects.MODELS[v.name].part_names
            root = ET.fromstring(objects.build_urdf(v.name, parts, {n: (0.5, 0.5, 0.5) for n, _ in parts}).split("\n", 1)[1])
            for link, (_, prims) in zip(root.iter("link"), parts, strict=True):
                assert len(prims) <= 16
                mass = float(link.find("inertial/mass").get("value"))
                com = np.array([float(x) for x in link.find("inertial/origin").get("xyz").split()])
                pts = np.concatenate([p.points() for p in prims if p.collide])
                assert mass >= objects.MIN_PART_MASS
                # the centre of mass lies inside the part's bounding box (it is the solids' mass-weighted centre)
                assert (com >= pts.min(0) - 1e-6).all() and (com <= pts.max(0) + 1e-6).all(), (v.params, link.get("name"))
                inertia = link.find("inertial/inertia")
                assert all(float(inertia.get(k)) > 0 for k in ("ixx", "iyy", "izz"))


@pytest.mark.parametrize("category", SEEN_CATEGORIES)
def test_varied_grasp_parts_fit_the_gripper_wherever_the_tables_do(category):
    pytest.importorskip("pybullet")
    from iga_jax.data.sim import scene
    from iga_jax.gripper import Gripper

    assert scene.SceneConfig().scale_jitter == JITTER
    stroke = Gripper().stroke_m
    grasp_parts = {p for i, p in grammar.CATEGORY_INTENTS[category].items() if grammar.INTENTS[i].action == "grasp"}
    upright = [0.0, 0.0, 0.0, 1.0]
    for s in (1 - JITTER, 1.0, 1 + JITTER):
        fixed = {p for p in grasp_parts if all(scene.part_fits_stroke({"model": m.name, "scale": s, "orientation": upright}, p, stroke)
                                                 for m in objects.models(unseen=False, category=category))}
        for v in _variants(category, 40, seed=2):
            b = {"model": v.name, "params": v.params, "scale": s, "orientation": upright}
            assert objects.body_model(b).params == v.params
            for p in fixed:
                assert scene.part_fits_stroke(b, p, stroke), (v.params, p, s)


W, H = 160, 120


@pytest.fixture(scope="module")
def varied_pair(tmp_path_factory):
    pytest.importorskip("pybullet")
    from iga_jax.data.sim import synth

    root = tmp_path_factory.mktemp("shapes")
    synth.synthesize(root / "varied", scenes=6, seed=5, workers=1, width=W, height=H, shapes="varied")
    synth.synthesize(root / "fixed", scenes=6, seed=5, workers=1, width=W, height=H)
    return root / "varied", root / "fixed"


def test_varied_dataset_is_valid_upright_reloadable_and_keeps_the_scene_draws(varied_pair):
    from iga_jax.data.dataset import Dataset
    from iga_jax.data.sim import scene
    from iga_jax.data.validate import validate

    varied, fixed = varied_pair
    assert validate(varied) == []
    assert json.loads((varied / "synth.json").read_text())["shapes"] == "varied"
    assert "shapes" not in json.loads((fixed / "synth.json").read_text())  # a fixed run's record is as before
    n_varied = 0
    for sv, sf in zip(Dataset(varied).scenes(), Dataset(fixed).scenes(), strict=True):
        spec_v, spec_f = sv.load_sim(), sf.load_sim()
        # Shapes come from a stream of their own: the camera and the sampled categories and base
        # models are the fixed run's; only the objects' parameters differ.
        assert spec_v["camera"] == spec_f["camera"]
        models_v = [b["model"] for b in spec_v["bodies"] if b.get("category") in objects.CATEGORIES]
        models_f = [b["model"] for b in spec_f["bodies"] if b.get("category") in objects.CATEGORIES]
        if sv.split != "test":
            assert {b["model"] for b in spec_v["bodies"] if "params" in b} and not any("params" in b for b in spec_f["bodies"])
        for b in spec_v["bodies"]:
            if b.get("category") not in objects.CATEGORIES:
                continue
            assert b["model"] in objects.MODELS
            if objects.MODELS[b["model"]].unseen:
                assert "params" not in b  # a held-out model in a test scene is the table's own
                continue
            assert "params" in b and b["params"] != objects.MODELS[b["model"]].params
            n_varied += 1
            if "orientation" in b:  # placed: it settled upright on the table (every model rests on its base)
                x, y, _, _ = b["orientation"]
                assert 1 - 2 * (x * x + y * y) > math.cos(math.radians(10)), (b["model"], b["params"])
        placed = {b["instance"] for b in spec_v["bodies"] if "orientation" in b}
        assert {o.id for o in sv.objects} <= placed | {0}
        assert sorted(models_v) == sorted(models_f)
    assert n_varied >= 12
    sc = next(Dataset(varied).scenes("train"))
    live = scene.reload_scene(sc.sim_path)
    try:
        rgb, _, _ = live.render()
        assert np.abs(rgb.astype(int) - sc.load_rgb()).mean() <= 1.0
    finally:
        live.close()


def test_cli_shapes_flag_documented_and_refused_on_the_evaluation_scenes(tmp_path):
    pytest.importorskip("pybullet")
    from tests.conftest import iga

    r = iga("data", "synth", "--help")
    assert r.returncode == 0 and "--shapes {fixed,varied}" in r.stdout and "held-out" in r.stdout
    r = iga("data", "synth", "--out", str(tmp_path / "e"), "--eval-scenes", "--shapes", "varied", "--size", "160x120")
    assert r.returncode != 0 and "--shapes" in r.stderr and "Traceback" not in r.stderr
    r = iga("data", "synth", "--out", str(tmp_path / "e"), "--scenes", "1", "--shapes", "odd")
    assert r.returncode != 0 and "Traceback" not in r.stderr


def test_ablation_rows_split_each_intent_by_object_split():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import shape_variation_ablation as ab

    # Four samples on 4x4 maps: the prediction's peak is inside the region for samples 0 and 3 only.
    region = np.zeros((4, 4, 4), bool)
    region[:, 0, 0] = True
    pred = np.full((4, 4, 4), 1.0 / 15)
    pred[:, 0, 0] = 0.0
    pred[:, 3, 3] = 1.0
    pred[[0, 3]] = pred[[0, 3]][:, ::-1, ::-1]  # peak moved onto (0, 0)
    pred /= pred.sum((1, 2), keepdims=True)
    d = {"pred": pred, "target": region / region.sum((1, 2), keepdims=True), "region": region,
         "image_id": np.array(["d1/0", "d1/0", "d2/0", "d2/1"]), "object_split": np.array(["seen", "unseen", "seen", "unseen"]),
         "intent": np.array(["pour", "pour", "open", "pour"])}
    r = ab.rows(d)
    assert r["all"] == {"n": 4, "top1_hit": 0.5}
    assert r["seen"]["top1_hit"] == 0.5 and r["unseen"]["top1_hit"] == 0.5
    assert r["intent:pour"] == {"n": 3, "top1_hit": pytest.approx(2 / 3)}
    assert r["intent:pour/unseen"] == {"n": 2, "top1_hit": 0.5}
    assert r["intent:open/seen"] == {"n": 1, "top1_hit": 0.0} and "intent:open/unseen" not in r
