"""The tiny config learns the synthetic task, and only because of the language fusion."""

import numpy as np
import pytest

from iga_jax import config, metrics
from iga_jax.train.evaluate import load_run, predict
from iga_jax.train.trainer import train


@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_cache):
    cfg = config.get_config("tiny", ["train.progress=false"])
    run = tmp_path_factory.mktemp("run") / "mult"
    result = train(cfg, run, tiny_cache)
    return run, result


def test_smoke_training_learns(trained):
    _, result = trained
    assert result["top1_hit"] >= 0.9, result
    assert result["sensitivity_pairs"] > 0 and result["instruction_sensitivity"] > 0.5


def test_the_run_records_the_conv_impl_it_resolved_to(trained, tiny_cache, tmp_path, monkeypatch):
    import json

    from iga_jax.ops import onednn

    run, _ = trained
    (entry,) = json.loads((run / "runtime.json").read_text())["starts"]
    want = "onednn" if onednn.available() is None else "lax"
    assert entry["conv_impl"] == {"configured": "onednn", "resolved": want} and entry["step"] == 0
    # Where the kernel cannot load, config.json still says onednn but the run says it ran lax.
    from iga_jax import ops

    monkeypatch.setattr(onednn, "available", lambda: "no C++ compiler: 'c++' is not on PATH")
    monkeypatch.setattr(ops, "_warned", set())  # the warning is once per process and reason
    cfg = config.get_config("tiny", ["train.progress=false", "train.steps=2", "train.eval_every=0"])
    with pytest.warns(RuntimeWarning, match="using lax"):
        train(cfg, tmp_path / "fallback", tiny_cache)
    saved = json.loads((tmp_path / "fallback" / "config.json").read_text())
    (entry,) = json.loads((tmp_path / "fallback" / "runtime.json").read_text())["starts"]
    assert saved["model"]["conv_impl"] == "onednn" and entry["conv_impl"]["resolved"] == "lax"


def test_without_fusion_stays_near_chance(tmp_path, tiny_cache):
    cfg = config.get_config("tiny", ["train.progress=false", "model.fusion=none"])
    result = train(cfg, tmp_path / "none", tiny_cache)
    # Four candidate parts per image and no way to tell which one is meant: chance is 0.25.
    assert result["top1_hit"] <= 0.5, result


def test_instruction_changes_the_map(trained, tiny_cache):
    from iga_jax.cache import FeatureCache

    run, _ = trained
    cfg, model, _ = load_run(run)
    cache = FeatureCache(tiny_cache)
    val = cache.indices("val")
    image_ids = cache.meta("image_id")[val]
    out = predict(model, cache, "val", cfg.train.eval_batch)
    checked = 0
    for img in np.unique(image_ids)[:16]:
        a, b = np.nonzero(image_ids == img)[0][:2]
        ra, rb = out["region"][a], out["region"][b]
        assert not (ra & rb).any()  # two different instructed parts
        np.testing.assert_array_equal(cache[val[a]]["vision"], cache[val[b]]["vision"])  # the same image
        # The same features with another instruction: each argmax lands in its own region.
        if metrics.top1_hit(out["logits"][a][None], ra[None])[0] and metrics.top1_hit(out["logits"][b][None], rb[None])[0]:
            checked += 1
    assert checked >= 14, checked
