"""Does the model's planning cost prefer the actions that reach the goal? A check for `cape eval mpc`.

For each goal episode, CAPE's planning cost (CEM's, in the plan's cost space and mode) of two action
sequences from the start frame: the recorded actions, which reach the goal, and the environment's straight
line to the goal (`Env.straight_line`; PushT: the pusher's, to the goal's pusher position), played open
loop. The share that matters is taken over the goals the straight line does NOT reach (in the simulator):
there, a cost that ranks the straight line first pulls CEM towards an outcome that fails, whichever
candidates it samples. A heuristic of the model's cost, not a bound on the planner: CEM searches all
sequences, not just these two.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from cape.model import CapeModel
from cape.plan.cem import DEFAULTS, CEMConfig, candidate_costs, goal_tokens

if TYPE_CHECKING:
    from cape.envs import Env
    from cape.envs.base import GoalEpisode

__all__ = ["CostRanking", "rank_costs"]


@dataclass(frozen=True)
class CostRanking:
    recorded: list[float]  # per episode: the model's cost of the recorded actions
    straight: list[float]  # per episode: its cost of the straight line
    straight_reaches: list[bool]  # per episode: the straight line, played open loop, reaches the goal

    def recorded_first(self, mask: Sequence[bool] | None = None) -> float:
        """% of the masked episodes the straight line misses where the recorded actions cost less; NaN if none."""
        missed = self._missed(mask)
        if not missed:
            return float("nan")
        return 100.0 * sum(self.recorded[i] < self.straight[i] for i in missed) / len(missed)

    def misses(self, mask: Sequence[bool] | None = None) -> int:
        """How many masked episodes the straight line misses (the denominator of `recorded_first`)."""
        return len(self._missed(mask))

    def _missed(self, mask: Sequence[bool] | None) -> list[int]:
        """Indices of the episodes in `mask` (all when None) that the straight line misses; none if not measured."""
        if not self.recorded:
            return []
        keep = mask if mask is not None else [True] * len(self.recorded)
        return [i for i, (k, hit) in enumerate(zip(keep, self.straight_reaches, strict=True)) if k and not hit]

    def medians(self) -> dict[str, float]:
        if not self.recorded:
            return {"recorded": float("nan"), "straight": float("nan")}
        return {"recorded": statistics.median(self.recorded), "straight": statistics.median(self.straight)}

    def summary(self, moving: Sequence[bool]) -> dict[str, object]:
        """The JSON of `cape eval mpc`'s "cost_ranking" (NaN: not measured, written as null)."""
        return {"recorded_first": self.recorded_first(), "recorded_first_block_moving": self.recorded_first(moving),
                "straight_misses": self.misses(), "straight_misses_block_moving": self.misses(moving),
                "median_cost": self.medians()}

    def describe(self, moving: Sequence[bool]) -> str:
        """The line `cape eval mpc` prints under its table."""
        if not self.recorded:
            return "cost ranking: not measured (the model's horizon is shorter than the goal's distance)"
        return (f"on the goals the straight line misses, the model's cost ranks the recorded actions first on "
                f"{self.recorded_first():.1f} % (n = {self.misses()}), block-moving "
                f"{self.recorded_first(moving):.1f} % (n = {self.misses(moving)})")


@torch.no_grad()
def rank_costs(model: CapeModel, env: Env, episodes: Sequence[GoalEpisode], space: str,
               cost: str = DEFAULTS.cost) -> CostRanking:
    """The model's cost of the recorded and of the straight-line actions, from each episode's start frame.

    Empty (not measured) for a model whose horizon is shorter than the recorded sequences: it cannot
    predict where they end.
    """
    out = CostRanking([], [], [])
    if any(len(ep.recorded) > model.config.horizon for ep in episodes):
        return out
    for ep in episodes:
        line = env.straight_line(ep.start, ep.goal, len(ep.recorded))
        cfg = CEMConfig(horizon=len(ep.recorded), space=space, cost=cost)
        costs = _costs(model, env, ep, np.stack([ep.recorded, line]), cfg)
        out.recorded.append(costs[0])
        out.straight.append(costs[1])
        out.straight_reaches.append(_reaches(env, ep, line))
    return out


def _costs(model: CapeModel, env: Env, ep: GoalEpisode, moves: np.ndarray, cfg: CEMConfig) -> list[float]:
    """moves: (S, H, A) raw action sequences -> the planner's cost of each from the episode's start frame."""
    env.set_state(ep.start)
    ctx = model.context(torch.from_numpy(env.render()[None]))
    goal = goal_tokens(model, model.context(torch.from_numpy(ep.goal_frame[None])), cfg.space)
    cand = model.normalize_actions(torch.from_numpy(moves.astype(np.float32)))[None]  # (1, S, H, A)
    return candidate_costs(model, ctx, goal, cand, cfg)[0].tolist()


def _reaches(env: Env, ep: GoalEpisode, moves: np.ndarray) -> bool:
    """Played open loop from the start state, do `moves` reach the goal at any step (the MPC success rule)?"""
    state = env.set_state(ep.start)
    if env.reached(state, ep.goal):
        return True
    for move in moves:
        state = env.step(move.astype(np.float64))
        if env.reached(state, ep.goal):
            return True
    return False
