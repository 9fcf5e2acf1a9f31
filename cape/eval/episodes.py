"""Held-out goal episodes of the closed-loop protocol (DINO-WM's), shared by `cape eval mpc`,
`cape eval ranking` and the gym-pusht runner's export (`cape eval episodes`).

Each episode: a trajectory of the environment's scripted data policy generated from a seed (never the
training seed 0); start = its first state, goal = its state `goal_steps` model steps later (default 5 =
25 env steps at PushT's stride 5, the DINO-WM protocol; 10 is the harder protocol where the block must be
pushed further), goal image = that state rendered. The block-moving subset = goals where the task's
objects move beyond the success test's tolerance between start and goal (`Env.objects_moved`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from cape.envs import Env, RunnerExport, get_env
from cape.envs.base import GOAL_STEPS, EnvSpec, GoalEpisode, episode_seeds
from cape.errors import CapeInputError

__all__ = [
    "GOAL_STEPS",
    "PLANNER_SEED",
    "GoalEpisode",
    "export",
    "goal_episode",
    "make_episodes",
    "moving_episodes",
    "planning_defaults",
    "start_frames",
]

MOVING_DRAWS = 20  # `moving_episodes` draws at most this many episodes per one it keeps


def step_budget(goal_steps: int) -> int:
    """Model steps an episode may take: three times the goal's distance (DINO-WM: 15 for 5-step goals)."""
    return 3 * goal_steps


def make_episodes(env: Env, seed: int, episodes: int, goal_steps: int = GOAL_STEPS) -> list[GoalEpisode]:
    """Held-out goal episodes: `goal_steps` model steps of a scripted trajectory from `seed`."""
    if goal_steps < 1:
        raise ValueError(f"goal_steps={goal_steps}: must be >= 1")
    return [goal_episode(env, s, goal_steps) for s in episode_seeds(seed, episodes)]


def moving_episodes(env: Env, seed: int, episodes: int, goal_steps: int = GOAL_STEPS) -> list[GoalEpisode]:
    """The first `episodes` block-moving episodes of `seed`'s stream (`cape eval mpc --moving-only`): the
    goals an expert demonstration gives, which the straight line rarely reaches. The stream is
    `make_episodes`'s, so these are exactly the moving subset of a long enough plain run of the same seed."""
    if goal_steps < 1:
        raise ValueError(f"goal_steps={goal_steps}: must be >= 1")
    limit = MOVING_DRAWS * episodes
    out = []
    for s in episode_seeds(seed, limit):
        ep = goal_episode(env, s, goal_steps)
        out += [ep] if ep.block_moving else []
        if len(out) == episodes:
            return out
    raise ValueError(f"only {len(out)} of {limit} episodes of seed {seed} move the task's objects "
                     f"(--goal-steps {goal_steps}): ask for fewer or use longer goals")


def start_frames(env: Env, episodes: list[GoalEpisode]) -> np.ndarray:
    """The frames the simulator renders at each episode's start -> (E, h, w, 3) uint8 (the env is left at the last)."""
    frames = []
    for ep in episodes:
        env.set_state(ep.start)
        frames.append(env.render())
    return np.stack(frames)


def goal_episode(env: Env, seed: np.random.SeedSequence, goal_steps: int) -> GoalEpisode:
    """One episode: start = the first state of the scripted trajectory from `seed`, goal = its last."""
    traj = env.scripted_episode(seed, goal_steps)
    start, goal = traj.state_at(env, 0), traj.state_at(env, -1)
    env.set_state(goal)
    goal_frame = env.render()
    error = float(np.abs(goal_frame.astype(np.int16) - traj.frames[-1].astype(np.int16)).max())
    return GoalEpisode(start, goal, goal_frame, traj.actions, env.objects_moved(start, goal), error)


# --- the runners' episodes file (`cape eval episodes`) --------------------------------------------------

PLANNER_SEED = "SeedSequence([seed, episode index, model step]).generate_state(1)[0]"


def planning_defaults(spec: EnvSpec) -> dict[str, Any]:
    """The schedule `cape eval mpc` plays this environment with when its flags are left out (EnvSpec.planning),
    so a runner plays the same by default; unset entries: the server's."""
    chosen = dataclasses.asdict(spec.planning)
    del chosen["goal_steps"]  # the protocol's own field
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
