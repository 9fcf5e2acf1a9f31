"""Dynamics frames (cape.dynamics): their targets and updates invert each other, PushT's distance is the
success test's, and a layout a frame cannot describe is refused with the fix."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from cape_sims.pusht import GENERATOR, STATE_NAMES, PushTState

from cape.dynamics import StateDynamics, frame_for, frame_names, get_frame, register_frame, wrap_angle
from cape.envs.pusht import goal_distance
from cape.errors import CapeInputError

PUSHT = get_frame("pusht", STATE_NAMES, 2)


def _states(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(n, 4, generator=g) * 400 + 50
    return torch.cat([pos, (torch.rand(n, 1, generator=g) * 2 - 1) * math.pi], 1)


@pytest.mark.parametrize("frame", [PUSHT, get_frame("residual", STATE_NAMES, 2)], ids=["pusht", "residual"])
def test_applying_a_moves_targets_lands_on_the_moved_state(frame) -> None:
    s, after = _states(64, 0), _states(64, 1)
    a = torch.randn(64, 2) * 40
    back = frame.apply(s, a, frame.targets(s, a, after))
    assert torch.allclose(back[:, :4], after[:, :4], atol=1e-3)
    assert wrap_angle(back[:, 4] - after[:, 4]).abs().max() < 1e-4


def test_pusht_distance_is_the_success_tests_terms() -> None:
    s, g = _states(32, 2).double(), _states(32, 3).double()
    ours = PUSHT.distance(s, g, torch.ones(5))
    theirs = [goal_distance(PushTState(a.numpy()), PushTState(b.numpy())) for a, b in zip(s, g, strict=True)]
    assert np.allclose(ours.numpy(), theirs, atol=1e-6)


def test_pusht_inputs_see_the_push_from_the_block() -> None:
    """Turning and moving the whole scene changes only the absolute part of the inputs: the relative pusher,
    its target and the action in the block's axes (the first 6 inputs) stay the same."""
    s, a = _states(16, 4), torch.randn(16, 2) * 30
    turn, shift = 0.7, torch.tensor([13.0, -21.0])
    rot = torch.tensor([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    moved = torch.cat([s[:, :2] @ rot.T + shift, s[:, 2:4] @ rot.T + shift, s[:, 4:] + turn], 1)
    assert torch.allclose(PUSHT.inputs(s, a)[:, :6], PUSHT.inputs(moved, a @ rot.T)[:, :6], atol=1e-3)


def test_the_pusht_frame_refuses_another_layout_and_names_the_fix() -> None:
    with pytest.raises(CapeInputError, match="--frame residual"):
        get_frame("pusht", ("x", "y"), 2)
    with pytest.raises(CapeInputError, match=r"unknown dynamics frame 'nope'.*pusht.*residual"):
        get_frame("nope", STATE_NAMES, 2)


def test_a_generator_finds_its_frame_and_others_get_residual() -> None:
    assert frame_for(GENERATOR) == "pusht" and frame_for("dot") == frame_for(None) == "residual"
    assert {"pusht", "residual"} <= set(frame_names())
    with pytest.raises(ValueError, match="registered already"):
        register_frame("pusht", type("Other", (), {}))


def test_an_unfitted_head_predicts_the_frames_own_guess() -> None:
    """Zero-initialised output: residual says nothing moves; PushT's says the pusher reaches its target."""
    s, a = _states(8, 5), torch.randn(8, 3, 2) * 20
    still = StateDynamics("residual", STATE_NAMES, 2, hidden=16, layers=1).rollout(s, a[:, None])
    assert torch.allclose(still, s[:, None, None].expand_as(still))
    pushed = StateDynamics("pusht", STATE_NAMES, 2, hidden=16, layers=1).rollout(s, a[:, None])
    assert torch.allclose(pushed[:, 0, -1, :2], s[:, :2] + a.sum(1), atol=1e-3)
    assert torch.allclose(pushed[:, 0, -1, 2:], s[:, 2:], atol=1e-3)


def test_residual_inputs_put_angles_as_sin_cos_and_pass_the_rest_as_they_are() -> None:
    s, a = _states(8, 2), torch.randn(8, 2)
    with_angle = get_frame("residual", STATE_NAMES, 2).inputs(s, a)  # STATE_NAMES ends in the block's angle
    want = torch.cat([s[:, :4], torch.sin(s[:, 4:]), torch.cos(s[:, 4:]), a], 1)
    assert torch.equal(with_angle, want)
    points = get_frame("residual", ("p0_x", "p0_y", "p1_x", "p1_y"), 2).inputs(s[:, :4], a)  # no angle
    assert torch.equal(points, torch.cat([s[:, :4], a], 1))
