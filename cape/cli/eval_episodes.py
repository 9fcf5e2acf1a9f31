"""`cape eval episodes --env ENV`: write `cape eval mpc`'s held-out goal episodes to a JSON file.

A runner outside this package (clients/pusht/run.py: only `cape_client` and gym-pusht; clients/metaworld/run.py:
only `cape_client` and Meta-World) replays the very episodes `cape eval mpc --seed S` plays from this file:
each episode's start and goal state, its block-moving flag and seed, and the protocol (goal steps, hold steps,
budget, success rule). What an environment writes of its states is its own (`cape.envs.RunnerExport`): PushT
writes gym-pusht's `reset_to_state` vectors, Meta-World the full MuJoCo states.

    cape eval episodes --env pusht --seed 1 --episodes 50 --out clients/pusht/episodes_seed1.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cape.atomic import write_json
from cape.cli.common import DEFAULT_SEED
from cape.envs import env_names
from cape.eval.episodes import export


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("episodes", help="write cape eval mpc's held-out goal episodes to JSON (for runners)")
    p.add_argument("--env", default="pusht", choices=env_names(), help="an environment with a runner's file format")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="as cape eval mpc --seed (episodes and planner)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--goal-steps", type=int, default=None,
                   help="as cape eval mpc --goal-steps (default: the env's, as there)")
    p.add_argument("--image-size", type=int, default=96, help="frame side of the generator (the states do not "
                                                              "depend on it)")
    p.add_argument("--out", type=Path, required=True, help="the JSON file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes}: must be >= 1")
    write_json(args.out, export(args.seed, args.episodes, args.goal_steps, args.image_size, args.env))
    return 0
