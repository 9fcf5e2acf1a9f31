"""The arm's dynamics frame (cape/envs/metaworld/dynamics.py): its targets and updates invert each other, it sees
the puck from the hand, and its distance puts the puck first (push's success term, the oracle's shaping) and
the hand second (what a reach goal asks)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cape_sims.metaworld import STATE_NAMES, MetaWorldState

from cape.dynamics import frame_for, get_frame
from cape.envs.metaworld import SPECS, MetaWorldPush
from cape.envs.metaworld.dynamics import HAND_CAP, HAND_WEIGHT
from cape.errors import CapeInputError

ARM = get_frame("metaworld", STATE_NAMES, 4)
ONES = torch.ones(7)


def _states(n: int, seed: int) -> torch.Tensor:
    """(n, 7) hand over the table, gripper opening, puck on the table."""
    g = torch.Generator().manual_seed(seed)
    hand = torch.rand(n, 3, generator=g) * torch.tensor([0.5, 0.45, 0.25]) + torch.tensor([-0.25, 0.45, 0.05])
    puck = torch.rand(n, 2, generator=g) * torch.tensor([0.4, 0.3]) + torch.tensor([-0.2, 0.5])
    return torch.cat([hand, torch.rand(n, 1, generator=g), puck, torch.full((n, 1), 0.02)], 1)


def test_applying_a_moves_targets_lands_on_the_moved_state() -> None:
    s, after, a = _states(64, 0), _states(64, 1), torch.rand(64, 4) * 2 - 1
    assert torch.allclose(ARM.apply(s, a, ARM.targets(s, a, after)), after, atol=1e-6)


def test_the_inputs_see_the_puck_from_the_hand() -> None:
    """Moving hand and puck together changes their absolute inputs only, not the puck relative to the hand."""
    s, a = _states(16, 2), torch.rand(16, 4) * 2 - 1
    moved = s + torch.tensor([0.07, -0.05, 0.0, 0.0, 0.07, -0.05, 0.0])
    assert torch.allclose(ARM.inputs(s, a)[:, 4:7], ARM.inputs(moved, a)[:, 4:7], atol=1e-6)
    assert not torch.allclose(ARM.inputs(s, a)[:, :3], ARM.inputs(moved, a)[:, :3])


def test_off_its_goal_the_distance_is_the_push_oracles_cost_behind_every_home_state() -> None:
    s, g = _states(256, 3).double(), _states(256, 4).double()
    d = ARM.distance(s, g, ONES).numpy()
    puck = (s[:, 4:] - g[:, 4:]).norm(dim=1).numpy() / 0.05
    cost = MetaWorldPush.goal_distance  # the oracle's: reads the two states alone
    oracle = [cost(None, MetaWorldState(a.numpy()), MetaWorldState(b.numpy()))  # type: ignore[arg-type]
              for a, b in zip(s, g, strict=True)]
    off = puck >= 1
    assert off.sum() > 200
    assert np.allclose(d[off], np.asarray(oracle)[off] + HAND_WEIGHT * HAND_CAP, atol=1e-9)
    assert d[~off].max(initial=0) < HAND_WEIGHT * HAND_CAP + 1 <= d[off].min()


def test_with_the_puck_home_the_hand_nearer_its_goal_costs_less() -> None:
    """A reach goal leaves the puck where it is: the distance then falls as the hand nears the goal's hand."""
    goal = _states(1, 5)[0]
    start = goal.clone()
    start[:3] += torch.tensor([0.2, -0.1, 0.1])
    path = torch.stack([start + (goal - start) * t for t in torch.linspace(0, 1, 6)])
    d = ARM.distance(path, goal, ONES)
    assert (d.diff() < 0).all() and d[-1] == 0


def test_both_tasks_data_fit_in_the_arm_frame_and_another_layout_is_refused() -> None:
    assert {frame_for(spec.generator) for spec in SPECS.values()} == {"metaworld"}
    with pytest.raises(CapeInputError, match="--frame residual"):
        get_frame("metaworld", STATE_NAMES, 2)
