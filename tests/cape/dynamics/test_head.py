"""StateDynamics: its rollout MLP through cape.fused's kernels is the Sequential it holds, still trains, and runs in its
weights' dtype while the states it rolls out stay fp32."""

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


def test_a_bf16_mlp_rolls_out_fp32_states_close_to_the_fp32_ones() -> None:
    f, state, actions = head(), torch.randn(2, 2) * 50 + 200, torch.randn(2, 16, 4, 2) * 10
    seen = torch.randn(256, 2) * 50 + 200  # statistics of a dataset in these units, so inputs are standardised
    f.set_stats(seen, torch.randn(256, 2) * 10, seen + torch.randn(256, 2))
    with torch.no_grad():
        want = f.rollout(state, actions)
        got = f.cast(torch.bfloat16).rollout(state, actions)
    assert f.in_mean.dtype == torch.float32 and got.dtype == torch.float32
    # the absolute state (~200) is never rounded to bf16 (0.4 % there would be ~1): only each step's change is
    assert not torch.equal(got, want) and (got - want).abs().max() < 0.01
