"""Latent prediction with SIGReg (LeWM): the predictor forecasts the encoder's own state tokens, end to end.

Each goal-convergent sample has two branches at offsets k1 != k2 of one window. The branch that starts
earlier, after |k2 - k1| of its actions, predicts the state token of the other branch's context frame, which
the batch has encoded anyway: a multi-step, teacher-forced prediction target at no extra encoder cost.
Without a stop-gradient both sides move, so the state tokens could collapse to a constant; SIGReg keeps them
near an isotropic Gaussian (Epps-Pulley on random 1-D projections; LeJEPA / LeWM), which also spreads what
the frames hold (the block's pose with the pusher's) over every direction instead of the few InfoNCE needs.
"""

from __future__ import annotations

import torch

__all__ = ["prediction_pairs", "sigreg"]

# the characteristic function is compared on t in [0, T_MAX]: where N(0, 1)'s is still > 1e-3
T_MAX, T_POINTS = 4.0, 17


def sigreg(x: torch.Tensor, directions: int, generator: torch.Generator) -> torch.Tensor:
    """x: (N, d) embeddings -> scalar Epps-Pulley statistic, averaged over `directions` random unit slices.

    0 when every slice is distributed as N(0, 1); it grows with N times the squared distance between the
    slice's empirical characteristic function and exp(-t^2 / 2), weighted by exp(-t^2 / 2).
    """
    n, d = x.shape
    a = torch.randn(d, directions, generator=generator).to(x.device)
    proj = x.float() @ (a / a.norm(dim=0, keepdim=True))  # (N, M)
    t = torch.linspace(0.0, T_MAX, T_POINTS, device=x.device)
    xt = proj[..., None] * t  # (N, M, T)
    gauss = torch.exp(-0.5 * t**2)
    err = (xt.cos().mean(0) - gauss) ** 2 + xt.sin().mean(0) ** 2  # (M, T): |ecf - cf|^2
    # the integrand is even in t, so twice the integral over [0, T_MAX]
    return 2 * n * torch.trapezoid(err * gauss, t, dim=1).mean()


def prediction_pairs(state: torch.Tensor, z: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """state: (2B, d) branch-major state tokens; z: (2B, H, d) predictions after each branch action;
    offsets: (2, B) -> (predicted (B, d), target (B, d)): the earlier branch's forecast of the later one's."""
    offsets = offsets.to(z.device)
    B = offsets.shape[1]
    early = (offsets[1] < offsets[0]).long()  # (B,) which branch starts first
    late = 1 - early
    rows = torch.arange(B, device=z.device)
    steps = offsets[late, rows] - offsets[early, rows] - 1  # (B,) in [0, H - 1]
    return z[early * B + rows, steps], state[late * B + rows]
