"""PushT's dynamics frame: the pusher and the push seen from the block, so one push is learnt for every pose.

Inputs: the pusher and its target relative to the block's centre of mass, in the block's own axes; the
action in those axes; the absolute positions of pusher and block (the walls); the block's sin/cos. Output:
the centre of mass's move in the block's axes, the block's turn, and how far the pusher falls short of its
target. The distance is the success test's terms: position error / 20 px + angle error / (pi/9), < 1 inside.
"""

from __future__ import annotations

import torch
from cape_sims.pusht import GENERATOR, STATE_NAMES, SUCCESS_ANGLE, SUCCESS_POS, T_COM

from cape.dynamics import register_frame, require_layout, wrap_angle

COM_Y = T_COM[1]  # the centre of mass sits on the block's y axis (T_COM[0] == 0)


def _to_block(v: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """World vectors (..., 2) -> the block's axes, for block angle cos c, sin s (...)."""
    return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def _to_world(v: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _com(state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """state (..., 5) -> the centre of mass (..., 2), cos and sin of the block angle (...)."""
    c, s = torch.cos(state[..., 4]), torch.sin(state[..., 4])
    return torch.stack([state[..., 2] - s * COM_Y, state[..., 3] + c * COM_Y], -1), c, s


class BlockFrame:
    widths = (12, 5)

    def __init__(self, state_names: tuple[str, ...], action_dim: int) -> None:
        require_layout("pusht", state_names, action_dim, STATE_NAMES, 2)

    def inputs(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        com, c, s = _com(state)
        rel = state[..., :2] - com
        return torch.cat([_to_block(rel, c, s), _to_block(rel + action, c, s), _to_block(action, c, s),
                          state[..., :2], com, s[..., None], c[..., None]], -1)

    def targets(self, state: torch.Tensor, action: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        com, c, s = _com(state)
        return torch.cat([_to_block(_com(after)[0] - com, c, s), wrap_angle(after[..., 4:] - state[..., 4:]),
                          after[..., :2] - state[..., :2] - action], -1)

    def apply(self, state: torch.Tensor, action: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        com, c, s = _com(state)
        com = com + _to_world(out[..., :2], c, s)
        angle = state[..., 4] + out[..., 2]
        block = torch.stack([com[..., 0] + torch.sin(angle) * COM_Y, com[..., 1] - torch.cos(angle) * COM_Y], -1)
        return torch.cat([state[..., :2] + action + out[..., 3:], block, angle[..., None]], -1)

    def errors(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        d = state - goal
        return torch.cat([d[..., :4] / SUCCESS_POS, wrap_angle(d[..., 4:]) / SUCCESS_ANGLE], -1)

    def distance(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        e = self.errors(state, goal, scale)
        return e[..., :4].norm(dim=-1) + e[..., 4].abs()


register_frame("pusht", BlockFrame, generator=GENERATOR)
