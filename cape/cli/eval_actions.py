"""`cape eval actions`: offline action matching with CEM (cape/eval/actions.py): L1 error and Action Score.

    cape eval actions --checkpoint runs/demo/model.safetensors --episodes 50 --pairs 50
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from typing import Any

import numpy as np

from cape.atomic import write_json
from cape.checkpoint import load_model
from cape.cli.common import add_common_args, held_out
from cape.eval.actions import Score, action_scale, draw_pairs, pair_bounds, plan_pairs, score
from cape.eval.sources import action_units
from cape.plan.cem import COST_MODES, COST_SPACES, DEFAULTS, CEMConfig, model_default_space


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
                   help="divisor to normalised units (default: the environment's, PushT 512 px; else 1)")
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
    scale = args.scale or action_scale(units)
    dims = min(args.position_dims, model.config.action_dim)
    planned = plan_pairs(model, pairs, _config(args), pair_bounds(source, units), args.seed)
    truth = np.stack([p.actions for p in pairs])
    scores = {"cape": score(planned, truth, dims, scale),
              "zero_action": score(np.zeros_like(truth), truth, dims, scale)}
    print_table(scores, len(pairs), len(episodes), units, scale, args)
    write_json(args.json, {**{k: asdict(v) for k, v in scores.items()}, "pairs": len(pairs),
                           "episodes": len(episodes), "units": units, "scale": scale, "position_dims": dims,
                           "options": _options(args)})
    return 0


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


def _options(args: argparse.Namespace) -> dict[str, Any]:
    keep = ("checkpoint", "data", "seed", "horizon", "samples", "iterations", "elites", "steps", "cost", "space",
            "bf16")
    return {k: str(v) if k in ("checkpoint", "data") and v is not None else v
            for k, v in vars(args).items() if k in keep}
