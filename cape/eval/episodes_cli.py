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
from typing import Any

from cape.envs import RunnerExport, env_names, get_env
from cape.envs.base import EnvSpec, episode_seeds
from cape.errors import CapeInputError
from cape.eval.cli_support import DEFAULT_SEED, write_json
from cape.eval.episodes import make_episodes, step_budget

PLANNER_SEED = "SeedSequence([seed, episode index, model step]).generate_state(1)[0]"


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


def planning_defaults(spec: EnvSpec) -> dict[str, Any]:
    """The schedule `cape eval mpc` plays this environment with when its flags are left out (EnvSpec.planning),
    so a runner plays the same by default; unset entries: the server's."""
    chosen = {"horizon": spec.planning.horizon, "execute": spec.planning.execute, "shrink": spec.planning.shrink,
              "space": spec.planning.space}
    return {k: v for k, v in chosen.items() if v is not None}


def export(seed: int, episodes: int, goal_steps: int | None = None, image_size: int = 96,
           env_name: str = "pusht") -> dict[str, Any]:
    """The episodes `cape eval mpc --env env_name --seed seed --episodes episodes --goal-steps goal_steps` plays
    (goal_steps None: the environment's, `EnvSpec.planning`)."""
    env = get_env(env_name)(image_size)
    goal_steps = goal_steps or env.spec.planning.goal_steps
    if not isinstance(env, RunnerExport):
        raise CapeInputError(f"environment {env_name!r} has no runner's episodes format: implement "
                             "cape.envs.RunnerExport on it", "env")
    eps = make_episodes(env, seed, episodes, goal_steps)
    seeds = episode_seeds(seed, len(eps))  # the generator's seed of each episode
    records = [{"index": i, "seed": {"entropy": int(seeds[i].entropy), "spawn_key": list(seeds[i].spawn_key)},
                **env.runner_episode(ep), "block_moving": ep.block_moving} for i, ep in enumerate(eps)]
    protocol = {"generator": env.spec.generator, **env.runner_protocol(), "seed": seed, "episodes": len(eps),
                "goal_steps": goal_steps, "hold_steps": env.hold_steps, "max_steps": step_budget(goal_steps),
                "image_size": image_size, "state_names": list(env.spec.state_names), "planner_seed": PLANNER_SEED,
                "planning": planning_defaults(env.spec)}
    return {"format": env.episodes_format, "protocol": protocol, "episodes": records}
