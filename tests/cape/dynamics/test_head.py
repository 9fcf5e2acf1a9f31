"""StateDynamics: its rollout MLP through cape.fused's kernels is the Sequential it holds, and still trains."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from cape import fused
from cape.dynamics import StateDynamics


def head() -> StateDynamics:
    torch.manual_seed(0)
    f = StateDynamics("residual", state_names=("x", "y"), action_dim=2, hidden=32, layers=3)
    nn.init.normal_(f.net[-1].weight, std=0.1)  # the head starts at zero: give its last layer something to say
    return f


def test_the_fused_rollout_matches_the_eager_one(monkeypatch: pytest.MonkeyPatch) -> None:
    f, state, actions = head(), torch.randn(2, 2), torch.randn(2, 16, 4, 2)
    with torch.no_grad():
        got = f.rollout(state, actions)
        monkeypatch.setattr(fused, "FUSED_DTYPES", ())
        want = f.rollout(state, actions)
    assert got.shape == (2, 16, 4, 2) and torch.allclose(got, want, atol=1e-5, rtol=1e-5)


def test_the_head_trains_through_the_eager_path() -> None:
    f = head()
    f(torch.randn(8, 2), torch.randn(8, 2)).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in f.net.parameters())
