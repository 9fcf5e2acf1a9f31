"""Observation encoders: images (B, 3, S, S) in [0, 1] -> tokens (B, T, encoder_dim).

Each encoder declares its input side and normalisation so the model can preprocess raw camera frames.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn

from cape.errors import EncoderWeightsMissingError

if TYPE_CHECKING:
    from cape.config import CapeConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ConvEncoder(nn.Module):
    """Trainable conv stem for the CPU demo: stride-2 stages, then one token per cell plus a position."""

    frozen = False
    mean = (0.5, 0.5, 0.5)
    std = (0.5, 0.5, 0.5)

    def __init__(self, cfg: CapeConfig) -> None:
        super().__init__()
        self.image_size = cfg.image_size
        layers: list[nn.Module] = []
        width = 3
        for out in cfg.conv_channels:
            layers += [nn.Conv2d(width, out, 3, stride=2, padding=1), nn.GroupNorm(8 if out % 8 == 0 else 1, out),
                       nn.GELU(), nn.Conv2d(out, out, 3, padding=1), nn.GELU()]
            width = out
        self.stem = nn.Sequential(*layers)
        self.pos = nn.Parameter(torch.zeros(1, cfg.num_tokens, cfg.encoder_dim))
        nn.init.normal_(self.pos, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 3, S, S) normalised -> (B, T, encoder_dim)."""
        feats = self.stem(x)  # (B, C, S/2^k, S/2^k)
        return feats.flatten(2).transpose(1, 2) + self.pos


class Dinov2Encoder(nn.Module):
    """Frozen DINOv2 through transformers.Dinov2Model: CLS + patch tokens (B, 1 + (S/14)^2, 384)."""

    frozen = True
    mean = IMAGENET_MEAN
    std = IMAGENET_STD

    def __init__(self, cfg: CapeConfig, pretrained: bool = True) -> None:
        super().__init__()
        from transformers import Dinov2Config, Dinov2Model  # lazy: importing transformers costs ~4 s

        self.image_size = cfg.image_size
        if pretrained:
            self.backbone = _load_dinov2(cfg.dinov2_source, Dinov2Model)
        else:
            self.backbone = Dinov2Model(_random_dinov2_config(cfg, Dinov2Config))
        self.backbone.requires_grad_(False)
        self.backbone.eval()

    def train(self, mode: bool = True) -> Dinov2Encoder:
        super().train(mode)
        self.backbone.eval()  # frozen: never leave eval mode
        return self

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 3, S, S) ImageNet-normalised -> (B, T, hidden)."""
        return self.backbone(pixel_values=x).last_hidden_state


def _random_dinov2_config(cfg: CapeConfig, config_cls: type) -> object:
    """ViT-S/14 shape (or smaller, for tests) with random weights; no download."""
    small = cfg.encoder_dim < 384
    return config_cls(
        hidden_size=cfg.encoder_dim, num_hidden_layers=2 if small else 12,
        num_attention_heads=max(1, cfg.encoder_dim // 64), intermediate_size=4 * cfg.encoder_dim,
        patch_size=14, image_size=cfg.image_size,
    )


def _load_dinov2(source: str, model_cls: type) -> nn.Module:
    """Load from a local folder or the Hugging Face cache only; never the network (fails in well under 1 s)."""
    path = Path(source).expanduser()
    if path.is_dir():
        try:
            return model_cls.from_pretrained(str(path), local_files_only=True)
        except OSError as exc:
            raise EncoderWeightsMissingError(
                f"DINOv2 weights not found in folder {path}: {exc}. "
                "Fix: point dinov2_source at a folder holding config.json and model.safetensors."
            ) from exc
    cache = _hf_hub_cache()
    try:
        return model_cls.from_pretrained(source, local_files_only=True)
    except OSError as exc:
        raise EncoderWeightsMissingError(
            f"DINOv2 weights {source!r} are neither a local folder nor in the Hugging Face cache "
            f"({Path(cache).expanduser()}). Fix: run `huggingface-cli download {source}` on a machine with "
            "network access, or set dinov2_source to a local folder, or use CapeModel(cfg, pretrained=False) "
            "for random weights."
        ) from exc


def _hf_hub_cache() -> str:
    """The hub cache folder `from_pretrained` actually searches ($HF_HUB_CACHE, else $HF_HOME/hub)."""
    try:
        from huggingface_hub import constants  # already imported by transformers

        return constants.HF_HUB_CACHE
    except ImportError:
        if os.environ.get("HF_HUB_CACHE"):
            return os.environ["HF_HUB_CACHE"]
        return str(Path(os.environ.get("HF_HOME", "~/.cache/huggingface")) / "hub")


def build_encoder(cfg: CapeConfig, pretrained: bool) -> nn.Module:
    if cfg.encoder == "dinov2":
        return Dinov2Encoder(cfg, pretrained=pretrained)
    return ConvEncoder(cfg)
