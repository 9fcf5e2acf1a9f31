"""`cape eval episodes --env pusht`: write `cape eval mpc`'s held-out goal episodes to a JSON file.

A runner outside this package (clients/pusht/run.py: only `cape_client` and gym-pusht) replays the very
episodes `cape eval mpc --seed S` plays from this file: each episode's start and goal state, its
block-moving flag and seed, and the protocol (goal steps, hold steps, budget, success thresholds).

gym-pusht's public reset (`env.reset(options={"reset_to_state": v})`) sets the block's position before its
angle, which turns the block about its centre of mass, so `v` is not where the block lands. Each state
therefore comes with the `reset_to_state` vector that lands on it (checked here to 1e-9 px), so the
runner needs neither the T's geometry nor gym-pusht's internals.

    cape eval episodes --env pusht --seed 1 --episodes 50 --out clients/pusht/episodes_seed1.json
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from cape.data.generate import episode_seeds
from cape.envs.pusht import HOLD_STEPS, PushT
from cape.eval.cli_support import DEFAULT_SEED, write_json
from cape.eval.episodes import GOAL_STEPS, GoalEpisode, make_episodes, step_budget
from cape.sim.pusht import GENERATOR, STATE_NAMES, SUCCESS_ANGLE, SUCCESS_POS, T_COM, PushTSim, PushTState, block_points

FORMAT = "cape.pusht-episodes/1"
RESET_TOLERANCE = 1e-9  # px / rad: how close gym-pusht's reset must land to the exported state


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("episodes", help="write cape eval mpc's held-out goal episodes to JSON (for runners)")
    # PushT only: the file is for a gym-pusht runner, and holds gym-pusht's reset vectors
    p.add_argument("--env", default="pusht", choices=["pusht"])
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="as cape eval mpc --seed (episodes and planner)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--goal-steps", type=int, default=GOAL_STEPS, help="as cape eval mpc --goal-steps")
    p.add_argument("--image-size", type=int, default=96, help="frame side of the generator (the states do not "
                                                              "depend on it)")
    p.add_argument("--out", type=Path, required=True, help="the JSON file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes}: must be >= 1")
    write_json(args.out, export(args.seed, args.episodes, args.goal_steps, args.image_size))
    return 0


def export(seed: int, episodes: int, goal_steps: int = GOAL_STEPS, image_size: int = 96) -> dict[str, Any]:
    """The episodes `cape eval mpc --seed seed --episodes episodes --goal-steps goal_steps` plays, as JSON data."""
    sim = PushT(image_size=image_size)
    eps = make_episodes(sim, seed, episodes, goal_steps)
    seeds = episode_seeds(seed, len(eps))  # the generator's seed of each episode
    records = [record(i, seeds[i], ep) for i, ep in enumerate(eps)]
    for r in records:
        check_reset(sim, r["start_reset"], r["start"])
        check_reset(sim, r["goal_reset"], r["goal"])
    return {"format": FORMAT, "protocol": protocol(seed, len(eps), goal_steps, image_size), "episodes": records}


def protocol(seed: int, episodes: int, goal_steps: int, image_size: int) -> dict[str, Any]:
    return {"generator": GENERATOR, "env": "gym_pusht/PushT-v0", "seed": seed, "episodes": episodes,
            "goal_steps": goal_steps, "hold_steps": HOLD_STEPS, "max_steps": step_budget(goal_steps),
            "image_size": image_size,
            "state_names": list(STATE_NAMES),
            "success": {"position_px": SUCCESS_POS, "angle_rad": SUCCESS_ANGLE,
                        "rule": "|(agent xy, block xy) - goal| < position_px and block angle error < angle_rad "
                                "at any model step within max_steps"},
            "planner_seed": "SeedSequence([seed, episode index, model step]).generate_state(1)[0]"}


def record(index: int, spawned: np.random.SeedSequence, ep: GoalEpisode) -> dict[str, Any]:
    """One episode as JSON; `spawned`: the generator's seed of this episode (`episode_seeds(seed, n)[index]`)."""
    return {"index": index, "seed": {"entropy": int(spawned.entropy), "spawn_key": list(spawned.spawn_key)},
            "start": ep.start.vector.tolist(), "goal": ep.goal.vector.tolist(),
            "start_reset": reset_to_state(ep.start), "goal_reset": reset_to_state(ep.goal),
            "block_moving": ep.block_moving}


def reset_to_state(state: PushTState) -> list[float]:
    """The `reset_to_state` that lands gym-pusht on `state`: the block position shifted so that turning it
    about its centre of mass (T_COM in the block's frame) afterwards brings its origin to `state.block`."""
    com = np.asarray([T_COM])
    block = block_points(state.block[None] - com, np.array([state.angle]), com)[0, 0]
    return [*state.agent.tolist(), *block.tolist(), state.angle]


def check_reset(sim: PushTSim, vector: list[float], state: list[float]) -> None:
    """Reset gym-pusht through its public option and check where it lands (pose as `PushTSim.state`)."""
    sim.env.reset(options={"reset_to_state": vector})
    error = float(np.abs(sim.state().vector - np.asarray(state)).max())
    if error > RESET_TOLERANCE:
        raise RuntimeError(f"gym-pusht's reset_to_state {vector} lands {error:.3g} away from {state}: has its reset "
                           "order changed? (see cape/eval/episodes_cli.py)")
