"""Does the model's planning cost prefer the actions that reach the goal? A check for `cape eval mpc`.

For each goal episode, CAPE's cost (CEM's: 1 - cos at the final step, in the plan's cost space) of two
action sequences from the start frame: the recorded actions, which reach the goal, and the pusher's
straight line to the goal's pusher position, which ends where they end but leaves the block behind. On a
block-moving goal, CEM can only beat the straight-line baseline where its cost ranks the recorded
actions first, so this share bounds what a better search could gain with the same model.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from cape.data.pusht import MAX_MOVE
from cape.model import CapeModel
from cape.plan.cem import CEMConfig, candidate_costs, goal_tokens
from cape.sim.pusht import PushTSim, PushTState

if TYPE_CHECKING:
    from cape.eval.mpc import GoalEpisode


@dataclass(frozen=True)
class CostRanking:
    recorded: list[float]  # per episode: the model's cost of the recorded actions
    straight: list[float]  # per episode: its cost of the straight line

    def recorded_first(self, mask: Sequence[bool] | None = None) -> float:
        """% of the (masked) episodes whose recorded actions cost less than the straight line; NaN if none."""
        if not self.recorded:  # not measured
            return float("nan")
        keep = mask if mask is not None else [True] * len(self.recorded)
        pairs = [(r, s) for r, s, k in zip(self.recorded, self.straight, keep, strict=True) if k]
        return 100.0 * sum(r < s for r, s in pairs) / len(pairs) if pairs else float("nan")

    def medians(self) -> dict[str, float]:
        if not self.recorded:
            return {"recorded": float("nan"), "straight": float("nan")}
        return {"recorded": statistics.median(self.recorded), "straight": statistics.median(self.straight)}

    def summary(self, moving: Sequence[bool]) -> dict[str, object]:
        """The JSON of `cape eval mpc`'s "cost_ranking"."""
        return {"recorded_first": self.recorded_first(), "recorded_first_block_moving": self.recorded_first(moving),
                "median_cost": self.medians()}

    def describe(self, moving: Sequence[bool]) -> str:
        if not self.recorded:
            return "cost ranking: not measured (the model's horizon is shorter than the goal's distance)"
        m = self.medians()
        return (f"model cost ranks the recorded actions below the straight line in {self.recorded_first():.1f} % "
                f"of episodes, {self.recorded_first(moving):.1f} % of block-moving ones (median cost "
                f"{m['recorded']:.4f} vs {m['straight']:.4f})")


def straight_line(start: PushTState, goal: PushTState, steps: int) -> np.ndarray:
    """(steps, 2) relative pusher moves, each clipped to MAX_MOVE per dimension, from start to goal's pusher."""
    agent, moves = start.agent.copy(), []
    for _ in range(steps):
        move = np.clip(goal.agent - agent, -MAX_MOVE, MAX_MOVE)
        moves.append(move)
        agent = agent + move
    return np.asarray(moves, dtype=np.float32)


@torch.no_grad()
def rank_costs(model: CapeModel, sim: PushTSim, episodes: Sequence[GoalEpisode], space: str) -> CostRanking:
    """The model's cost of the recorded and of the straight-line actions, from each episode's start frame.

    Empty (not measured) for a model whose horizon is shorter than the recorded sequences: it cannot
    predict where they end.
    """
    recorded: list[float] = []
    straight: list[float] = []
    if any(len(ep.recorded) > model.config.horizon for ep in episodes):
        return CostRanking(recorded, straight)
    for ep in episodes:
        sim.set_state(ep.start)
        ctx = model.context(torch.from_numpy(sim.render()[None]))
        goal = goal_tokens(model, model.context(torch.from_numpy(ep.goal_frame[None])), space)
        moves = np.stack([ep.recorded, straight_line(ep.start, ep.goal, len(ep.recorded))])  # (2, H, A)
        cand = model.normalize_actions(torch.from_numpy(moves.astype(np.float32)))[None]  # (1, 2, H, A)
        cfg = CEMConfig(horizon=len(ep.recorded), space=space)
        cost = candidate_costs(model, ctx, goal, cand, cfg)[0].tolist()
        recorded.append(cost[0])
        straight.append(cost[1])
    return CostRanking(recorded, straight)
