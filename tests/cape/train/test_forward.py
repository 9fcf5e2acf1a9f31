"""The training forward pass: branch actions, swap partners and the per-branch final prediction."""

from __future__ import annotations

import torch

from cape.config import CapeConfig
from cape.model import CapeModel
from cape.train.forward import BranchForward, branch_inputs, shift_actions, swap_partner


def test_shift_actions_left_aligns_the_remaining_actions() -> None:
    window = torch.arange(1, 13, dtype=torch.float32).view(2, 3, 2)  # B 2, H 3, A 2
    out, lengths = shift_actions(window, torch.tensor([1, 3]))
    assert lengths.tolist() == [2, 0]
    assert out[0].tolist() == [[3.0, 4.0], [5.0, 6.0], [0.0, 0.0]]  # a_{t+1}, a_{t+2}, padding
    assert (out[1] == 0).all()  # k = H: no actions left


def test_swap_partner_stays_in_group() -> None:
    group = torch.tensor([0, 0, 0, 1, 1, 1])
    partner = swap_partner(group)
    assert partner.tolist() == [1, 2, 0, 4, 5, 3]
    assert (group[partner] == group).all() and (partner != torch.arange(6)).all()


def test_branch_inputs_and_swap_validity() -> None:
    window = torch.randn(4, 3, 2)
    window[1] = window[0]  # samples 0 and 1 swap with each other and have the same actions: no negatives
    offsets = torch.tensor([[0, 0, 1, 3], [2, 1, 3, 0]])
    x = branch_inputs(torch.zeros(8, 4, 4, 3, dtype=torch.uint8), window, offsets, torch.tensor([0, 0, 1, 1]))
    assert x.actions.shape == (2, 4, 3, 2) and x.lengths.tolist() == [[3, 3, 2, 0], [1, 2, 0, 3]]
    torch.testing.assert_close(x.actions[1, 0, :1], window[0, 2:])
    torch.testing.assert_close(x.swapped[0, 0], window[1])  # partner of 0 is 1 (same group)
    torch.testing.assert_close(x.swapped[0, 2, :2], window[3, 1:])  # partner of 2 is 3, same offset
    # invalid: the same actions (samples 0, 1) or no actions to swap (offset H)
    assert x.swap_valid.tolist() == [[False, False, True, False], [False, False, False, True]]


def test_branch_forward_uses_state_for_empty_branches() -> None:
    torch.manual_seed(0)
    model = CapeModel(CapeConfig.preset("tiny")).eval()
    H = model.config.horizon
    frames = torch.randint(0, 256, (4, 16, 16, 3), dtype=torch.uint8)
    window = torch.randn(2, H, 2)
    offsets = torch.tensor([[0, H], [1, 0]])
    x = branch_inputs(frames, window, offsets, torch.tensor([0, 0]))
    with torch.no_grad():
        u, s, z_state, z, hard, tokens = BranchForward(model)(x)
        ctx = model.context(frames)
    assert u.shape == s.shape == (2, 2, model.config.proj_dim)
    assert z_state.shape == (4, model.config.d_model) and z.shape == (4, H, model.config.d_model)
    torch.testing.assert_close(z_state, model.encode_state(ctx))
    torch.testing.assert_close(tokens, ctx.tokens)  # the branch contexts' tokens, for the patch decoder
    assert hard.shape == (0, model.config.proj_dim)  # no hard-negative frames given
    state = model.project(model.encode_state(ctx))  # context rows: branch 1 of samples 0, 1, then branch 2
    torch.testing.assert_close(u[0, 1], state[1])  # offset H: the target frame's own state token
    full = model.project(model.predict(ctx.select(slice(0, 1)), window[:1])[:, -1])
    torch.testing.assert_close(u[0, 0], full[0])
    short = model.project(model.predict(ctx.select(slice(2, 3)), window[:1, 1:])[:, -1])
    torch.testing.assert_close(u[1, 0], short[0])  # offset 1: H - 1 actions, the last prediction
