"""Targets of the frame reconstruction loss: every frame at the decoder's size, looked up per batch.

As for the state head (cape/train/state_targets.py), the state token of a branch's context frame f redraws f,
and the prediction after the branch's j-th action (j = 1..length) redraws frame f + j: the decoder then
learns how the actions move what is in view. Pixels only: no state column is read.

In most robot frames the background fills nearly every pixel and never changes, so a plain mean squared error
is met by drawing the average frame (the objects a blur). With `foreground` w > 0 a pixel weighs
1 + w x its distance from the average frame of the data (in [0, 1] colour units): whatever moves — the robot,
the objects — counts more, whatever it is. No knowledge of any object goes into it.

With `orient` the targets also hold the frame's oriented-gradient map (`oriented_gradients`, a HOG-like target
as in MaskFeat, Wei et al. 2022). A decoder that knows where an object is but not how it is turned can draw
the blob that minimises its pixels' error, but the directions of its edges then average to nothing. A generic
image filter, again with no knowledge of any object.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cape.config import COLOUR_CHANNELS
from cape.loss import recon_loss

# Sobel kernels for d/dx and d/dy, scaled so a step of 1 across one pixel reads about 1
_SOBEL = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8
EDGE_SCALE = 8.0  # so an edge's channels weigh about as much as the colour channels beside them


def oriented_gradients(x: torch.Tensor) -> torch.Tensor:
    """x: (M, 3, S, S) colour in [0, 1] -> (M, 3, S, S): the grey image's gradient g = |g| (cos θ, sin θ) as
    EDGE_SCALE x |g| x (cos 2θ, sin 2θ, 1): the edge's direction, doubled so that an edge and its reverse agree."""
    grey = F.pad(x.mean(1, keepdim=True) * 2 - 1, (1, 1, 1, 1), mode="replicate")  # no edge at the border
    kernels = torch.stack([_SOBEL, _SOBEL.t()])[:, None].to(x)
    gx, gy = F.conv2d(grey, kernels).unbind(1)
    mag = (gx * gx + gy * gy).clamp_min(1e-8).sqrt()
    return EDGE_SCALE * torch.stack([(gx * gx - gy * gy) / mag, 2 * gx * gy / mag, mag], 1)


class FrameTargets:
    """The dataset's frames (N, S, S, 3) uint8 at the decoder's side S, normalised as the encoder's input."""

    def __init__(self, frames: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...],
                 foreground: float = 0.0, orient: bool = False) -> None:
        """frames: (N, S, S, 3) uint8, the whole dataset at the decoder's side (uint8: a quarter of float's memory);
        foreground: the weight of a pixel's distance from the average frame (0: every pixel alike);
        orient: the targets also hold the frames' oriented-gradient maps (the decoder's `recon_orient`)."""
        self.frames, self.foreground, self.orient = frames, foreground, orient
        self.mean = torch.tensor(mean).view(1, 3, 1, 1)
        self.std = torch.tensor(std).view(1, 3, 1, 1)
        total = torch.zeros(frames.shape[1:], dtype=torch.float64)
        for i in range(0, len(frames), 4096):  # the average frame (S, S, 3) in [0, 1], without a float copy
            total += frames[i:i + 4096].double().sum(0)
        self.average = (total / max(len(frames), 1) / 255.0).float().permute(2, 0, 1)[None]  # (1, 3, S, S)

    def pixels(self, index: torch.Tensor, device: torch.device) -> tuple[torch.Tensor, torch.Tensor | None]:
        """index: (M,) frame ids -> the targets (M, C, S, S): normalised pixels (C = 3), then with `orient` their
        oriented-gradient maps (C = 6); and the pixel weights (M, 1, S, S), or None with `foreground` 0, on `device`."""
        x = self.frames[index.cpu()].permute(0, 3, 1, 2).float() / 255.0
        weights = None if self.foreground <= 0 else 1.0 + self.foreground * (x - self.average).abs().mean(1, True)
        target = (x - self.mean) / self.std
        if self.orient:
            target = torch.cat([target, oriented_gradients(x)], 1)
        return target.to(device), None if weights is None else weights.to(device)

    def batch(self, frame_index: torch.Tensor, lengths: torch.Tensor, horizon: int, device: torch.device) -> FrameBatch:
        """frame_index: (2B,) branch context frames; lengths: (2B,) -> their frames and the H frames after each."""
        frame_index = frame_index.cpu()
        ahead = (frame_index[:, None] + torch.arange(1, horizon + 1)).clamp(max=len(self.frames) - 1)  # (2B, H)
        valid = (torch.arange(horizon)[None] < lengths.cpu()[:, None]).flatten().to(device)
        return FrameBatch(self.pixels(frame_index, device), self.pixels(ahead.flatten(), device), valid)


@dataclass(frozen=True)
class FrameBatch:
    """One batch's reconstruction targets, looked up once and shared by the losses below."""

    seen: tuple[torch.Tensor, torch.Tensor | None]  # the context frames: targets (2B, C, S, S), weights
    ahead: tuple[torch.Tensor, torch.Tensor | None]  # frame f + j after j actions, flattened (2B H, ...)
    valid: torch.Tensor  # (2B H,) bool: within the branch's actions

    def loss(self, draw: torch.nn.Module, state: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """state: (2B, d) the contexts' state tokens; z: (2B, H, d) the predictions -> loss and its log."""
        own = recon_loss(draw(state), self.seen[0], None, self.seen[1])
        pred = recon_loss(draw(z.flatten(0, 1)), self.ahead[0], self.valid, self.ahead[1])
        return (own + pred) / 2, {"recon_loss": own.item(), "recon_pred_loss": pred.item()}

    def patch_loss(self, draw: torch.nn.Module, tokens: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """tokens: (2B, T, d) the contexts' tokens -> the patch decoder's loss and its log (colour only)."""
        loss = recon_loss(draw(tokens), self.seen[0][:, :COLOUR_CHANNELS], None, self.seen[1])
        return loss, {"recon_patch_loss": loss.item()}
