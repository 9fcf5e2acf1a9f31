"""The frame decoders: heads that redraw the frame a state token, or the context tokens, describe.

The frame decoder redraws the frame from a state token, or from a predicted token the frame the actions lead
to (PlaNet's and Dreamer's reconstruction auxiliary). A contrastive objective keeps only what tells futures
apart; redrawing the frame makes an encoder trained from scratch keep every object in view, and redrawing the
predicted frames makes the decoder learn how the actions move them. It learns from pixels alone.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cape.config import CapeConfig

__all__ = ["FrameDecoder", "PatchDecoder"]


class FrameDecoder(nn.Module):
    """z (..., d) -> (..., C, S, S), S = `recon_size`: the frame in the encoder's normalised pixels (C = 3), then
    with `recon_orient` its oriented-gradient map (C = 6; cape.train.frame_targets.oriented_gradients).

    A linear map to a 4 x 4 grid of `recon_width` channels, then one transposed conv per doubling, the
    channels halved each time; the last doubling draws the C channels.
    """

    def __init__(self, cfg: CapeConfig) -> None:
        super().__init__()
        width, stages = cfg.recon_width, cfg.recon_stages
        self.width = width
        self.grid = nn.Linear(cfg.d_model, width * 16)
        layers: list[nn.Module] = []
        for i in range(stages):
            c_in, c_out = width >> i, (cfg.recon_channels if i == stages - 1 else width >> (i + 1))
            layers += [nn.GELU(), nn.ConvTranspose2d(c_in, c_out, kernel_size=4, stride=2, padding=1)]
        self.up = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        lead = z.shape[:-1]
        x = self.grid(z.reshape(-1, z.shape[-1])).view(-1, self.width, 4, 4)
        x = self.up(x)
        return x.view(*lead, *x.shape[1:])


class PatchDecoder(nn.Module):
    """Context tokens (B, T, d), T = g x g -> (B, 3, S, S): each token's linear map to its own S/g x S/g patch."""

    def __init__(self, cfg: CapeConfig) -> None:
        super().__init__()
        self.grid = math.isqrt(cfg.num_tokens)
        self.patch = cfg.recon_size // self.grid
        self.draw = nn.Linear(cfg.d_model, 3 * self.patch ** 2)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        B, g, p = tokens.shape[0], self.grid, self.patch
        x = self.draw(tokens).view(B, g, g, 3, p, p)  # token (row, col) -> its patch
        return x.permute(0, 3, 1, 4, 2, 5).reshape(B, 3, g * p, g * p)
