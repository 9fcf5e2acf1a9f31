"""CapeConfig: presets, validation messages, serialisation."""

from __future__ import annotations

import dataclasses
import json

import pytest

from cape.config import PRESETS, CapeConfig


@pytest.mark.parametrize("name", ["paper", "demo", "tiny"])
def test_presets_build_and_are_named(name):
    cfg = CapeConfig.preset(name)
    assert cfg.name == name
    assert cfg.d_model % cfg.n_heads == 0
    assert len(cfg.action_names) == cfg.action_dim
    assert cfg.num_tokens > 0


def test_paper_preset_matches_paper_appendix_a():
    cfg = CapeConfig.preset("paper")
    assert (cfg.encoder, cfg.image_size, cfg.encoder_dim) == ("dinov2", 224, 384)
    assert (cfg.d_model, cfg.n_heads, cfg.n_ctx_layers, cfg.n_dec_layers, cfg.mlp_ratio) == (384, 8, 3, 6, 4)
    assert cfg.horizon == 5
    assert cfg.temperature == 0.07
    assert cfg.num_tokens == 257  # CLS + 16 x 16 patches


def test_tiny_tokens_and_head_dim():
    cfg = CapeConfig.preset("tiny")
    assert cfg.num_tokens == (16 // 4) ** 2
    assert cfg.head_dim == 16


def test_preset_is_frozen_and_replace_returns_new():
    cfg = CapeConfig.preset("tiny")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon = 3  # type: ignore[misc]
    other = cfg.replace(horizon=3)
    assert other.horizon == 3 and cfg.horizon == 4


def test_unknown_preset_suggests_close_name():
    with pytest.raises(ValueError, match="did you mean 'demo'") as info:
        CapeConfig.preset("dem")
    assert "'dem'" in str(info.value)


def test_unknown_preset_without_close_match_lists_choices():
    with pytest.raises(ValueError, match="unknown preset") as info:
        CapeConfig.preset("zzzzzzzz")
    msg = str(info.value)
    assert "did you mean" not in msg
    for name in PRESETS:
        assert name in msg


def test_d_model_not_divisible_by_heads():
    with pytest.raises(ValueError, match=r"d_model=30.*n_heads=4"):
        CapeConfig(d_model=30, n_heads=4)


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"n_ctx_layers": -1}, "n_ctx_layers=-1"),
        ({"n_dec_layers": -2}, "n_dec_layers=-2"),
        ({"n_dec_layers": 0}, "n_dec_layers=0"),
        ({"horizon": 0}, "horizon=0"),
        ({"d_model": -8}, "d_model=-8"),
        ({"image_size": 2.5}, "image_size=2.5"),
        ({"action_dim": 3}, "action_dim=3"),  # action_names still has 2 entries
        ({"temperature": 0.0}, "temperature=0.0"),
        ({"dropout": 1.0}, "dropout=1.0"),
        ({"encoder": "resnet"}, "encoder='resnet'"),
        ({"image_size": 60}, "image_size=60"),  # not divisible by conv stride 8
        ({"conv_channels": ()}, "conv_channels=()"),
        ({"conv_channels": (32, 64, 96)}, "conv_channels[-1]=96"),
        ({"encoder": "dinov2", "image_size": 30, "encoder_dim": 32}, "image_size=30"),
    ],
)
def test_validation_names_the_value(changes, needle):
    with pytest.raises(ValueError) as info:
        CapeConfig(**changes)
    assert needle in str(info.value)


def test_zero_ctx_layers_is_allowed_ablation():
    assert CapeConfig.preset("tiny").replace(n_ctx_layers=0).n_ctx_layers == 0


@pytest.mark.parametrize("name", ["paper", "demo", "tiny"])
def test_to_dict_from_dict_round_trip(name):
    cfg = CapeConfig.preset(name)
    data = cfg.to_dict()
    assert isinstance(data["conv_channels"], list) and isinstance(data["action_names"], list)
    back = CapeConfig.from_dict(json.loads(json.dumps(data)))  # survives JSON
    assert back == cfg
    assert isinstance(back.conv_channels, tuple) and isinstance(back.action_names, tuple)


def test_from_dict_partial_uses_defaults():
    cfg = CapeConfig.from_dict({"horizon": 3})
    assert cfg.horizon == 3
    assert cfg == CapeConfig(horizon=3)


def test_from_dict_rejects_unknown_fields():
    data = CapeConfig.preset("tiny").to_dict()
    data["n_layerz"] = 3
    data["colour"] = "red"
    with pytest.raises(ValueError, match="unknown config fields") as info:
        CapeConfig.from_dict(data)
    assert "n_layerz" in str(info.value) and "colour" in str(info.value)


def test_from_dict_validates_values():
    data = CapeConfig.preset("tiny").to_dict()
    data["n_heads"] = 5
    with pytest.raises(ValueError, match="n_heads=5"):
        CapeConfig.from_dict(data)
