"""`cape eval ranking --env ENV`: the cost-ranking check of `cape eval mpc` alone, in seconds.

The same held-out goal episodes as `cape eval mpc` (same `--seed`, same generator), without the closed-loop
runs: does the model's planning cost rank the recorded actions below the environment's straight line (PushT:
the pusher's) on the goals that line misses? A quick check of a checkpoint before the minutes of an MPC run
(cape/eval/ranking.py).

    cape eval ranking --env pusht --checkpoint runs/mine/model.safetensors --episodes 200 --seed 2
"""

from __future__ import annotations

import argparse
from typing import Any

from cape.atomic import write_json
from cape.checkpoint import load_model
from cape.cli.common import add_common_args
from cape.eval.episodes import GOAL_STEPS, make_episodes
from cape.eval.ranking import CostRanking, rank_costs
from cape.eval.sources import env_for
from cape.plan.cem import COST_MODES, COST_SPACES, DEFAULTS, model_default_space


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ranking", help="does the model's cost prefer the recorded actions to a straight line?")
    add_common_args(p, episodes=200, data=False)
    p.add_argument("--space", choices=list(COST_SPACES), default=None,
                   help="cost space (default: the model's: dynamics for a model with a dynamics head, else latent)")
    p.add_argument("--cost", choices=list(COST_MODES), default=DEFAULTS.cost,
                   help=f"cost mode: final step or all (default: {DEFAULTS.cost})")
    p.add_argument("--bf16", action="store_true", help="the weights cast to bf16")
    p.add_argument("--goal-steps", type=int, default=GOAL_STEPS,
                   help="goal this many model steps ahead, as `cape eval mpc --goal-steps` (at most the model's H)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes}: must be >= 1")
    model = load_model(args.checkpoint, args.threads, args.bf16)
    args.space = args.space or model_default_space(model.config)
    env = env_for(model, args.env, args.image_size)
    episodes = make_episodes(env, args.seed, args.episodes, args.goal_steps)
    moving = [e.block_moving for e in episodes]
    ranking = rank_costs(model, env, episodes, args.space, args.cost)
    print(f"cost ranking: {len(episodes)} goal episodes (seed {args.seed}, {sum(moving)} block-moving), "
          f"space {args.space}, cost {args.cost}")
    print(ranking.describe(moving))
    write_json(args.json, report(ranking, moving, args))
    return 0


def report(ranking: CostRanking, moving: list[bool], args: argparse.Namespace) -> dict[str, Any]:
    return {**ranking.summary(moving), "episodes": len(moving), "block_moving": sum(moving),
            "options": {"space": args.space, "cost": args.cost, "bf16": args.bf16},
            "protocol": {"seed": args.seed, "checkpoint": str(args.checkpoint)}}
