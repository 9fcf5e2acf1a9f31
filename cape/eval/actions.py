"""`cape eval actions`: offline action matching (paper Appendix C; JEPA-WM's Action Score).

From (o_t, o_{t+H}) pairs of held-out episodes, CEM (H = 3, CEM defaults for N, J, K) plans H actions; the
error E is the mean L1 distance to the recorded actions over the position dimensions and the H steps,
and Action Score = max(0, 800 * (0.1 - E)).

Units. PushT actions are relative pusher moves in px of the 512 x 512 workspace. JEPA-WM's threshold 0.1
is meant for DROID's end-effector position deltas in metres, where a planner's errors are a few centimetres;
in raw px, 0.1 would be a tenth of a pixel and every planner would score 0. Dividing by the workspace side
(px / 512) puts PushT on a comparable 0..1 scale of the arena, so the score uses E in px / 512 (0.1 = 51 px).
E is reported in both units. For other data, `--scale` sets the divisor (default 1: the data's own units).

    cape eval actions --checkpoint runs/demo/model.safetensors --episodes 50 --pairs 50
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from cape.data.format import Dataset
from cape.data.pusht import MAX_MOVE
from cape.eval.cli_support import EpisodeList, action_units, add_common_args, held_out, load_model, write_json
from cape.eval.policies import spec_bounds
from cape.model import CapeModel
from cape.plan.cem import COST_MODES, COST_SPACES, DEFAULTS, Bounds, CEMConfig, model_default_space, plan_images
from cape.sim.pusht import ACTION_UNITS, WORKSPACE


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


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("actions", help="offline action matching with CEM: L1 error and Action Score")
    add_common_args(p, episodes=50)
    p.add_argument("--pairs", type=int, default=50, help="(o_t, o_{t+H}) pairs drawn from the episodes")
    p.add_argument("--horizon", type=int, default=3)
    p.add_argument("--samples", type=int, default=DEFAULTS.samples)
    p.add_argument("--iterations", type=int, default=DEFAULTS.iterations)
    p.add_argument("--elites", type=int, default=DEFAULTS.elites)
    p.add_argument("--steps", type=int, default=20, help="model steps per generated episode")
    p.add_argument("--position-dims", type=int, default=3, help="the first this-many dims are positions")
    p.add_argument("--scale", type=float, default=None,
                   help="divisor to normalised units (default: 512 for PushT px, else 1)")
    p.add_argument("--cost", choices=list(COST_MODES), default=DEFAULTS.cost,
                   help="CEM cost on the last predicted step (paper) or the mean over all steps")
    p.add_argument("--space", choices=list(COST_SPACES), default=None,
                   help="cost space (cape.plan.costs; default: the model's: dynamics for a model with a dynamics "
                        "head, else latent)")
    p.add_argument("--bf16", action="store_true", help="plan with the weights cast to bf16")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    model = load_model(args.checkpoint, args.threads, args.bf16)
    args.space = args.space or model_default_space(model.config)
    source, episodes = held_out(args, model, args.steps)
    pairs = draw_pairs(source, episodes, args.horizon, args.pairs, args.seed)
    units = action_units(source)
    scale = args.scale or (WORKSPACE if units == ACTION_UNITS else 1.0)
    dims = min(args.position_dims, model.config.action_dim)
    planned = plan_pairs(model, pairs, _config(args), _bounds(model, source, units), args.seed)
    truth = np.stack([p.actions for p in pairs])
    scores = {"cape": score(planned, truth, dims, scale),
              "zero_action": score(np.zeros_like(truth), truth, dims, scale)}
    print_table(scores, len(pairs), len(episodes), units, scale, args)
    write_json(args.json, {**{k: asdict(v) for k, v in scores.items()}, "pairs": len(pairs),
                           "episodes": len(episodes), "units": units, "scale": scale, "position_dims": dims,
                           "options": _options(args)})
    return 0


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


def print_table(scores: dict[str, Score], pairs: int, episodes: int, units: str, scale: float,
                args: argparse.Namespace) -> None:
    print(f"offline action matching: {pairs} pairs from {episodes} held-out episodes; CEM H={args.horizon} "
          f"N={args.samples} J={args.iterations} K={args.elites}")
    print(f"E = mean L1 over the position dims, in {units}; normalised = E / {scale:g}; "
          "Action Score = max(0, 800 (0.1 - normalised E))")
    print(f"{'method':<14} {'E (raw)':>9} {'E (normalised)':>15} {'Action Score':>13} {'net-move L1 (raw)':>18}")
    for name, s in scores.items():
        print(f"{name:<14} {s.l1_raw:>9.2f} {s.l1_normalised:>15.4f} {s.action_score:>13.1f} {s.net_l1_raw:>18.2f}")


def _config(args: argparse.Namespace) -> CEMConfig:
    return CEMConfig(horizon=args.horizon, samples=args.samples, elites=args.elites,
                     iterations=args.iterations, cost=args.cost, space=args.space)


def _bounds(model: CapeModel, source: Dataset | EpisodeList, units: str) -> Bounds | None:
    """Generated episodes: their environment's action range (as `cape eval mpc`); a file of PushT moves: the
    generator's action scale; other data gets no bounds."""
    if isinstance(source, EpisodeList):
        return spec_bounds(source.spec)
    return Bounds.symmetric(MAX_MOVE, model.config.action_dim) if units == ACTION_UNITS else None


def _options(args: argparse.Namespace) -> dict[str, Any]:
    keep = ("checkpoint", "data", "seed", "horizon", "samples", "iterations", "elites", "steps", "cost", "space",
            "bf16")
    return {k: str(v) if k in ("checkpoint", "data") and v is not None else v
            for k, v in vars(args).items() if k in keep}
