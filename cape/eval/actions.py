"""`cape eval actions`: offline action matching (paper Appendix C; JEPA-WM's Action Score).

From (o_t, o_{t+H}) pairs of held-out episodes, CEM (H = 3, CEM defaults for N, J, K) plans H actions; the
error E is the mean L1 distance to the recorded actions over the position dimensions and the H steps,
and Action Score = max(0, 800 * (0.1 - E)).

Units. PushT actions are relative pusher moves in px of the 512 x 512 workspace. JEPA-WM's threshold 0.1
is meant for DROID's end-effector position deltas in metres, where a planner's errors are a few centimetres;
in raw px, 0.1 would be a tenth of a pixel and every planner would score 0. Dividing by the workspace side
(px / 512) puts PushT on a comparable 0..1 scale of the arena, so the score uses E in px / 512 (0.1 = 51 px).
E is reported in both units. For other data, `--scale` sets the divisor (default 1: the data's own units).

The command: `cape eval actions` (cape/cli/eval_actions.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from cape.data.format import Dataset
from cape.envs import spec_of_units
from cape.eval.policies import spec_bounds
from cape.eval.sources import EpisodeList
from cape.model import CapeModel
from cape.plan.cem import Bounds, CEMConfig, plan_images


@dataclass(frozen=True)
class Pair:
    start: np.ndarray  # o_t (S, S, 3)
    goal: np.ndarray  # o_{t+H}
    actions: np.ndarray  # (H, A) recorded a_{t:t+H-1}


@dataclass(frozen=True)
class Score:
    l1_raw: float  # mean L1 error in the data's units
    l1_normalised: float  # the same divided by the scale (PushT: px / 512)
    action_score: float  # max(0, 800 * (0.1 - l1_normalised))
    # Diagnostic, not JEPA-WM's metric: L1 of the net move (sum over the H steps), raw units. Many
    # sequences reach the same frame (PushT moves that miss the block commute), so a planner can get the
    # net move right and still differ from the recorded steps.
    net_l1_raw: float


def draw_pairs(source: Any, episodes: list[int], horizon: int, n: int, seed: int) -> list[Pair]:
    """`n` (o_t, o_{t+H}, a_{t:t+H-1}) pairs drawn uniformly over every valid (episode, t), seeded."""
    eps = [source.episode(i) for i in episodes]
    slots = [(e, t) for e, ep in enumerate(eps) for t in range(len(ep.frames) - horizon)]
    if not slots:
        raise ValueError(f"no episode has more than {horizon} frames (the planning horizon)")
    rng = np.random.default_rng(seed)
    picked = rng.choice(len(slots), size=min(n, len(slots)), replace=False)
    return [Pair(eps[e].frames[t], eps[e].frames[t + horizon], np.asarray(eps[e].actions[t:t + horizon]))
            for e, t in (slots[i] for i in sorted(picked))]


def plan_pairs(model: CapeModel, pairs: list[Pair], cfg: CEMConfig, bounds: Bounds | None,
               seed: int) -> np.ndarray:
    """CEM from each pair's start frame to its goal frame -> planned raw actions (P, H, A)."""
    out = []
    for i, p in enumerate(pairs):
        start, goal = torch.from_numpy(p.start[None]), torch.from_numpy(p.goal[None])
        actions, _ = plan_images(model, start, goal, cfg, bounds=bounds, seeds=[seed * 100_003 + i])
        out.append(actions[0].numpy())
    return np.stack(out)


def score(planned: np.ndarray, truth: np.ndarray, dims: int, scale: float) -> Score:
    """Mean L1 over the first `dims` action dims and every step, and JEPA-WM's Action Score."""
    err = float(np.abs(planned[..., :dims] - truth[..., :dims]).mean())
    net = float(np.abs(planned[..., :dims].sum(axis=-2) - truth[..., :dims].sum(axis=-2)).mean())
    norm = err / scale
    return Score(err, norm, max(0.0, 800.0 * (0.1 - norm)), net)


def pair_bounds(source: Dataset | EpisodeList, units: str) -> Bounds | None:
    """Generated episodes: their environment's action range (as `cape eval mpc`); a file whose actions are
    in a registered environment's units: that environment's range; other data gets no bounds."""
    spec = source.spec if isinstance(source, EpisodeList) else spec_of_units(units)
    return spec_bounds(spec) if spec is not None else None


def action_scale(units: str) -> float:
    """The divisor to normalised units: the registered environment's (`EnvSpec.action_scale`), else 1."""
    spec = spec_of_units(units)
    return spec.action_scale if spec is not None else 1.0
