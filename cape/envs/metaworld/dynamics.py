"""The arm's dynamics frame (Meta-World reach-v3 / push-v3): the puck seen from the hand, so a grasp or a push
learnt at one place on the table is known at every other.

Inputs: the hand's position (the table's edges and the arm's reach), the gripper's opening, the puck relative
to the hand, the puck's table position, the action. Output: how far the hand falls short of its mocap target
(the action moves the target `HOLD_STEPS` x 1 cm per unit), the gripper's change, the puck's move.

The distance serves both tasks with one model, the puck first: while the puck is off its goal (error >= 5 cm,
push's success radius), its error / 5 cm plus `HAND_SHAPING` x the hand's distance to the puck / 5 cm (the
oracle's shaping: the puck's term is flat until the hand touches it, so a short search would never find the
puck), plus a constant that puts every such state behind every state with the puck home; with the puck home,
its error plus `HAND_WEIGHT` x the hand's error / 5 cm (capped at `HAND_CAP`), which is what a reach goal
(the puck left where it is) asks.
"""

from __future__ import annotations

import torch
from cape_sims.metaworld import ACTION_SCALE, STATE_NAMES

from cape.dynamics import register_frame, require_layout
from cape.envs.metaworld.env import HAND_SHAPING, HOLD_STEPS, SPECS, SUCCESS_HAND, SUCCESS_OBJECT

__all__ = ["HAND_WEIGHT", "HandFrame"]

HAND_WEIGHT = 0.5  # the goal hand's weight, once the puck is home
HAND_CAP = 10.0  # the hand's error in the distance is capped at 10 x 5 cm, beyond the table's reach
TARGET_MOVE = ACTION_SCALE * HOLD_STEPS  # m the hand's target moves per unit action in one model step
HAND, GRIP, PUCK = slice(0, 3), slice(3, 4), slice(4, 7)


class HandFrame:
    widths = (13, 7)

    def __init__(self, state_names: tuple[str, ...], action_dim: int) -> None:
        require_layout("metaworld", state_names, action_dim, STATE_NAMES, 4)

    def inputs(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        hand, puck = state[..., HAND], state[..., PUCK]
        return torch.cat([hand, state[..., GRIP], puck - hand, puck[..., :2], action], -1)

    def targets(self, state: torch.Tensor, action: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        short = after[..., HAND] - state[..., HAND] - TARGET_MOVE * action[..., :3]
        return torch.cat([short, after[..., GRIP] - state[..., GRIP], after[..., PUCK] - state[..., PUCK]], -1)

    def apply(self, state: torch.Tensor, action: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        hand = state[..., HAND] + TARGET_MOVE * action[..., :3] + out[..., HAND]
        return torch.cat([hand, state[..., GRIP] + out[..., GRIP], state[..., PUCK] + out[..., PUCK]], -1)

    def errors(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        d = state - goal
        return torch.cat([d[..., HAND] / SUCCESS_HAND, d[..., GRIP], d[..., PUCK] / SUCCESS_OBJECT], -1)

    def distance(self, state: torch.Tensor, goal: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        e = self.errors(state, goal, scale)
        puck = e[..., PUCK].norm(dim=-1)
        home = puck + HAND_WEIGHT * e[..., HAND].norm(dim=-1).clamp(max=HAND_CAP)
        reach = (state[..., PUCK] - state[..., HAND]).norm(dim=-1) / SUCCESS_OBJECT
        return torch.where(puck < 1, home, puck + HAND_SHAPING * reach + HAND_WEIGHT * HAND_CAP)


for _spec in SPECS.values():
    register_frame("metaworld", HandFrame, generator=_spec.generator)
