"""The inverse dynamics head: the actions that lead from one state token to another, learned from pixels.

CAPE's decoder answers "where do these actions lead?"; this head answers the question a planner asks, "which
actions lead from here to there in h steps?": a small MLP over the state token z_t of the current frame, the
state token z_g of the goal frame and the number of steps h, trained on the recorded actions between frames
t and t + h of the training episodes (hindsight relabelling: every later frame of an episode is a goal its
actions reached). It needs no state column and no object poses, only frames and actions, so it fits a
robot dataset as recorded (`cape fit-inverse`, cape/train/inverse.py). The planner "inverse"
(cape/plan/inverse.py) plays its proposal; PLDM trains the same kind of head as an auxiliary.

    >>> import torch
    >>> head = InverseDynamics(d=16, horizon=5, action_dim=2, hidden=32, layers=2)
    >>> head(torch.zeros(3, 16), torch.zeros(3, 16), torch.tensor([1, 3, 5])).shape  # (B, H, A)
    torch.Size([3, 5, 2])
"""

from __future__ import annotations

import itertools

import torch
from torch import nn
from torch.nn import functional as F

from cape.errors import CapeInputError

__all__ = ["InverseDynamics", "check_steps"]


class InverseDynamics(nn.Module):
    """(z (B, d), goal (B, d), steps (B,) in 1..H) -> normalised actions (B, H, A); rows past `steps` are the
    head's guess of what follows and are not trained."""

    def __init__(self, d: int, horizon: int, action_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        widths = [2 * d + horizon] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in itertools.pairwise(widths):
            blocks += [nn.Linear(a, b), nn.GELU()]
        self.mlp = nn.Sequential(*blocks, nn.Linear(widths[-1], horizon * action_dim))

    def forward(self, z: torch.Tensor, goal: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        check_steps(steps, self.horizon)
        h = F.one_hot(steps.long() - 1, self.horizon).to(z.dtype)
        out = self.mlp(torch.cat([z, goal.to(z.dtype), h], -1))
        return out.view(*z.shape[:-1], self.horizon, self.action_dim)


def check_steps(steps: torch.Tensor, horizon: int) -> None:
    """CapeInputError unless every step count is an integer in [1, horizon]."""
    if steps.is_floating_point() or not bool(((steps >= 1) & (steps <= horizon)).all()):
        raise CapeInputError(f"inverse steps must be integers in [1, {horizon}] (the head's horizon), got "
                             f"{steps.tolist()}", "steps")
