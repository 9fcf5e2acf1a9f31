"""Held-out goal episodes of the PushT closed-loop protocol (DINO-WM's), shared by `cape eval mpc`,
`cape eval ranking` and the gym-pusht runner.

Each episode: a trajectory generated from a seed (the PushT generator, never the training seed 0);
start = its first state, goal = its state `goal_steps` model steps later (default 5 = 25 env steps at
stride 5, the DINO-WM protocol; 10 is the harder protocol where the block must be pushed further),
goal image = that state rendered. The block-moving subset = goals where the block moves > 20 px or turns
> pi/9 between start and goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cape.data.pusht import episode_seeds, generate_episode
from cape.sim.pusht import SUCCESS_ANGLE, SUCCESS_POS, PushTSim, PushTState, angle_diff

GOAL_STEPS = 5  # model steps from start to goal (DINO-WM: 25 env steps at frame stride 5)
STRIDE = 5


@dataclass(frozen=True)
class GoalEpisode:
    start: PushTState
    goal: PushTState
    goal_frame: np.ndarray  # (S, S, 3) the goal state rendered
    recorded: np.ndarray  # (goal_steps, 2) the actions that led from start to goal
    block_moving: bool
    frame_error: float  # max |rendered goal - recorded frame| in pixel levels (0 = identical)


def make_episodes(sim: PushTSim, seed: int, episodes: int, image_size: int,
                  goal_steps: int = GOAL_STEPS) -> list[GoalEpisode]:
    """Held-out goal episodes: `goal_steps` model steps of a generated trajectory from `seed`."""
    if goal_steps < 1:
        raise ValueError(f"goal_steps={goal_steps}: must be >= 1")
    out = []
    for s in episode_seeds(seed, episodes):
        traj = generate_episode(s, goal_steps, sim.stride, image_size, sim=sim)
        start, goal = PushTState(traj.states[0].astype(np.float64)), PushTState(traj.states[-1].astype(np.float64))
        sim.set_state(goal)
        goal_frame = sim.render()
        error = float(np.abs(goal_frame.astype(np.int16) - traj.frames[-1].astype(np.int16)).max())
        out.append(GoalEpisode(start, goal, goal_frame, traj.actions, is_block_moving(start, goal), error))
    return out


def is_block_moving(start: PushTState, goal: PushTState) -> bool:
    return bool(np.linalg.norm(goal.block - start.block) > SUCCESS_POS
                or angle_diff(goal.angle, start.angle) > SUCCESS_ANGLE)
