import dataclasses

import pytest

from iga_jax import config
from iga_jax.errors import ConfigError


def test_registry_has_required_entries():
    assert {"tiny", "b32", "b16"} <= set(config.names())
    b32 = config.get_config("b32").model
    assert (b32.feat_hw, b32.feat_dim, b32.text_dim) == (24, 24 * 32, 512)
    assert b32.map_hw >= 96
    b16 = config.get_config("b16").model
    assert (b16.feat_hw, b16.feat_dim) == (48, 768)


def test_configs_are_frozen():
    cfg = config.get_config("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.train.steps = 3


def test_every_field_has_a_comment_and_appears_in_help():
    text = config.describe(config.get_config("b32"))
    for section in (config.ModelConfig, config.DataConfig, config.TrainConfig):
        docs = config.field_docs(section)
        for f in dataclasses.fields(section):
            assert docs.get(f.name), f"{section.__name__}.{f.name} has no comment"
    for key in config.all_fields():
        assert key + "=" in text


def test_overrides_parse_types():
    cfg = config.get_config("tiny", ["train.steps=7", "train.lr=0.5", "model.fusion=film", "model.widths=8,8,4", "data.verify_on_start=false", "--train.seed=3"])
    assert cfg.train.steps == 7 and cfg.train.lr == 0.5 and cfg.train.seed == 3
    assert cfg.model.fusion == "film" and cfg.model.widths == (8, 8, 4)
    assert cfg.data.verify_on_start is False


def test_unknown_config_suggests_nearest():
    with pytest.raises(ConfigError, match="did you mean 'tiny'"):
        config.get_config("tinny")


def test_unknown_field_and_wrong_type_name_the_field():
    with pytest.raises(ConfigError, match="model.fusion"):
        config.get_config("tiny", ["model.fusoin=add"])
    with pytest.raises(ConfigError, match="train.steps: expected int, found 'many'"):
        config.get_config("tiny", ["train.steps=many"])
    with pytest.raises(ConfigError, match="model.fusion: expected one of"):
        config.get_config("tiny", ["model.fusion=concat"])
    with pytest.raises(ConfigError, match="same length"):
        config.get_config("tiny", ["model.widths=8,8"])


def test_dict_roundtrip():
    cfg = config.get_config("b16", ["model.fusion=add"])
    assert config.from_dict(config.to_dict(cfg)) == cfg
