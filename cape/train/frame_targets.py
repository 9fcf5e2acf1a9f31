"""Targets of the frame reconstruction loss: every frame at the decoder's size, looked up per batch.

As for the state head (cape/train/state_targets.py), the state token of a branch's context frame f redraws f,
and the prediction after the branch's j-th action (j = 1..length) redraws frame f + j: the decoder then
learns how the actions move what is in view. Pixels only: no state column is read.
"""

from __future__ import annotations

import torch

from cape.loss import recon_loss


class FrameTargets:
    """The dataset's frames (N, S, S, 3) uint8 at the decoder's side S, normalised as the encoder's input."""

    def __init__(self, frames: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        """frames: (N, S, S, 3) uint8, the whole dataset at the decoder's side (uint8: a quarter of float's memory)."""
        self.frames = frames
        self.mean = torch.tensor(mean).view(1, 3, 1, 1)
        self.std = torch.tensor(std).view(1, 3, 1, 1)

    def targets(self, index: torch.Tensor) -> torch.Tensor:
        """index: (M,) frame ids -> (M, 3, S, S) normalised pixels."""
        x = self.frames[index.cpu()].permute(0, 3, 1, 2).float() / 255.0
        return (x - self.mean) / self.std

    def loss(self, draw: torch.nn.Module, frame_index: torch.Tensor, lengths: torch.Tensor, state: torch.Tensor,
             z: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """frame_index: (2B,) branch context frames; lengths: (2B,); state: (2B, d); z: (2B, H, d)."""
        dev, H = state.device, z.shape[1]
        frame_index = frame_index.cpu()
        ahead = (frame_index[:, None] + torch.arange(1, H + 1)).clamp(max=len(self.frames) - 1)  # (2B, H)
        valid = (torch.arange(H)[None] < lengths.cpu()[:, None]).flatten().to(dev)
        own = recon_loss(draw(state), self.targets(frame_index).to(dev))
        pred = recon_loss(draw(z.flatten(0, 1)), self.targets(ahead.flatten()).to(dev), valid)
        return (own + pred) / 2, {"recon_loss": own.item(), "recon_pred_loss": pred.item()}

