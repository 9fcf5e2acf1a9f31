"""The keypoint net: K image points that follow what moves, learned from frames alone.

A small conv net maps the encoder's input image to K heatmaps at a quarter of its side; the expected position
of each softmax-normalised map is a keypoint (x, y) in [-1, 1] (the spatial softmax of Finn et al. 2016). It is
trained with no label (`cape fit-keypoints`, cape/train/keypoints.py): a decoder redraws a frame t' of an
episode from the appearance of another frame t and the keypoints of both (Jakab et al. 2018). The background
and the fixed parts of the scene come from frame t; only the keypoints say what moved, so they come to sit on
the moving objects' parts. Two points on a rigid object give its heading, which the single state token of
the pixel-only models had not learnt (docs/evaluation.md, issue 24). The inverse head reads the keypoints
beside the state token (`CapeModel.plan_state`), and a dynamics head over them (`cape fit-dynamics --keypoints`)
lets CEM plan in the "keypoints" cost space.

    >>> import torch
    >>> net = KeypointNet(keypoints=4, width=8)
    >>> net(torch.zeros(2, 3, 64, 64)).shape  # (B, K, 2)
    torch.Size([2, 4, 2])
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["KeypointNet", "conv_block", "gaussian_maps", "keypoint_names", "spatial_moments", "spatial_softmax"]


def keypoint_names(keypoints: int) -> tuple[str, ...]:
    """The names of the 2K numbers `plan_state` and the keypoint dynamics head hold: kp0_x, kp0_y, kp1_x, ..."""
    return tuple(f"kp{i}_{axis}" for i in range(keypoints) for axis in "xy")


def conv_block(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
    """A 3 x 3 conv, GroupNorm and GELU."""
    return [nn.Conv2d(c_in, c_out, 3, stride, 1), nn.GroupNorm(8 if c_out % 8 == 0 else 1, c_out), nn.GELU()]


class KeypointNet(nn.Module):
    """(B, 3, S, S) normalised images -> keypoints (B, K, 2), each (x, y) in [-1, 1], x to the right, y down."""

    def __init__(self, keypoints: int, width: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(*conv_block(3, width // 2, 2), *conv_block(width // 2, width, 2),
                                 *conv_block(width, width, 1), nn.Conv2d(width, keypoints, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return spatial_softmax(self.net(x))

    def moments(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, S, S) -> (keypoints (B, K, 2), each heatmap's spread (B, K)): see `spatial_moments`."""
        return spatial_moments(self.net(x))


def spatial_moments(maps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """maps (B, K, h, w) -> (the expected (x, y) in [-1, 1] of each map's softmax over its pixels (B, K, 2), the
    expected squared distance from it (B, K), fp32): a map with two modes far apart has a wide spread."""
    B, K, h, w = maps.shape
    p = maps.float().flatten(2).softmax(-1).view(B, K, h, w)
    xs, ys = (torch.linspace(-1, 1, n, device=maps.device) for n in (w, h))
    px, py = p.sum(2), p.sum(3)  # (B, K, w), (B, K, h): the marginals
    mx, my = (px * xs).sum(-1), (py * ys).sum(-1)
    spread = (px * xs**2).sum(-1) - mx**2 + (py * ys**2).sum(-1) - my**2
    return torch.stack([mx, my], -1), spread


def spatial_softmax(maps: torch.Tensor) -> torch.Tensor:
    """maps (B, K, h, w) -> the expected (x, y) in [-1, 1] of each map's softmax over its pixels, (B, K, 2)."""
    return spatial_moments(maps)[0].to(maps.dtype)


def gaussian_maps(points: torch.Tensor, size: int, sigma: float = 0.1) -> torch.Tensor:
    """points (B, K, 2) in [-1, 1] -> (B, K, size, size): a Gaussian of width `sigma` at each point."""
    c = torch.linspace(-1, 1, size, device=points.device, dtype=points.dtype)
    gx = torch.exp(-((c - points[..., :1]) ** 2) / (2 * sigma**2))  # (B, K, size)
    gy = torch.exp(-((c - points[..., 1:]) ** 2) / (2 * sigma**2))
    return gy[..., :, None] * gx[..., None, :]
