"""Observation encoders: the conv stem, and DINOv2 failing fast and clearly without weights."""

from __future__ import annotations

import time

import pytest
import torch

from cape import CapeConfig, CapeModel
from cape.encoders import ConvEncoder, Dinov2Encoder, build_encoder
from cape.errors import CapeError, EncoderWeightsMissingError

DINO_TINY = {"encoder": "dinov2", "image_size": 28, "encoder_dim": 32, "d_model": 32, "n_heads": 2,
             "n_ctx_layers": 1, "n_dec_layers": 1, "horizon": 3, "action_dim": 2,
             "proj_hidden": 16, "proj_dim": 8}


@pytest.fixture
def offline_hub(tmp_path, monkeypatch):
    """An empty, offline Hugging Face cache under tmp_path; transformers imported beforehand (~4 s)."""
    pytest.importorskip("transformers")
    home = tmp_path / "hf_home"
    home.mkdir()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(home))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    from huggingface_hub import constants
    from transformers import Dinov2Model  # noqa: F401 - import cost is not what we time

    # huggingface_hub reads these at import time; point the already-imported module at the empty cache too.
    monkeypatch.setattr(constants, "HF_HOME", str(home))
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(home / "hub"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    return home / "hub"


def test_conv_encoder_tokens():
    torch.manual_seed(0)
    cfg = CapeConfig.preset("tiny")
    enc = build_encoder(cfg, pretrained=True)  # "pretrained" is irrelevant for the trainable conv stem
    assert isinstance(enc, ConvEncoder) and not enc.frozen
    out = enc(torch.randn(3, 3, cfg.image_size, cfg.image_size))
    assert out.shape == (3, cfg.num_tokens, cfg.encoder_dim)
    assert all(p.requires_grad for p in enc.parameters())


def test_missing_hub_weights_fail_fast(offline_hub):
    source = "cape-tests/no-such-dinov2-model"
    cfg = CapeConfig(dinov2_source=source, **DINO_TINY)
    start = time.perf_counter()
    with pytest.raises(EncoderWeightsMissingError) as info:
        CapeModel(cfg, pretrained=True)
    elapsed = time.perf_counter() - start
    assert elapsed < 5.0, f"took {elapsed:.1f} s: it must not wait on the network"
    msg = str(info.value)
    assert source in msg
    assert str(offline_hub) in msg  # names the cache that was searched
    assert "pretrained=False" in msg  # and says how to proceed
    assert isinstance(info.value, CapeError) and isinstance(info.value, FileNotFoundError)


def test_empty_local_folder_fails_fast(offline_hub, tmp_path):
    folder = tmp_path / "dinov2-empty"
    folder.mkdir()
    cfg = CapeConfig(dinov2_source=str(folder), **DINO_TINY)
    start = time.perf_counter()
    with pytest.raises(EncoderWeightsMissingError) as info:
        CapeModel(cfg, pretrained=True)
    elapsed = time.perf_counter() - start
    assert elapsed < 5.0, f"took {elapsed:.1f} s"
    msg = str(info.value)
    assert str(folder) in msg
    assert "config.json" in msg  # says what the folder should hold


def test_local_folder_with_weights_loads(offline_hub, tmp_path):
    """A folder written by save_pretrained is a valid dinov2_source (the offline deployment route)."""
    torch.manual_seed(1)
    cfg = CapeConfig(**DINO_TINY)
    random_enc = Dinov2Encoder(cfg, pretrained=False)
    folder = tmp_path / "dinov2-local"
    random_enc.backbone.save_pretrained(str(folder))
    loaded = Dinov2Encoder(cfg.replace(dinov2_source=str(folder)), pretrained=True)
    x = torch.randn(2, 3, 28, 28)
    torch.testing.assert_close(loaded(x), random_enc(x))
    assert all(not p.requires_grad for p in loaded.parameters())
