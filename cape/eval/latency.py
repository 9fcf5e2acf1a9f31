"""`cape eval mpc --latency-steps D`: what a plan that takes D model steps costs a robot, blocking or not.

The simulator runs on while the planner works, as a robot does. Blocking, the robot holds still (zero actions,
what PushT's and the arm's relative actions mean) for the D steps of every plan, and then executes it.
Overlapping (`MPCController(overlap=True)`), it keeps executing its current chunk: D steps before the chunk
ends it plans from the newest frame, with the chunk's rest as the plan's `prefix` (padded with holds when the
chunk is shorter than D), so the next chunk is ready when the current one ends and starts from where the robot
will be. The first plan of an episode has nothing to overlap and blocks in both. D = 0 is the usual protocol.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from cape.envs import Env
from cape.eval.episodes import GoalEpisode
from cape.eval.policies import RecedingCEM

__all__ = ["Latency", "run_delayed_episode"]


@dataclass(frozen=True)
class Latency:
    """D model steps per plan; `overlap`: plan during the current chunk's last D steps instead of waiting."""

    steps: int
    overlap: bool

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"--latency-steps {self.steps}: must be >= 0 model steps")

    @property
    def name(self) -> str:
        return f"cape_{'overlap' if self.overlap else 'blocking'}_d{self.steps}"


class _Run:
    """One episode's clock: the state, the frame and the model step, advanced one action at a time."""

    def __init__(self, env: Env, ep: GoalEpisode, max_steps: int) -> None:
        self.env, self.ep, self.max_steps = env, ep, max_steps
        self.state, self.t = env.set_state(ep.start), 0
        self.frame = env.render()

    @property
    def over(self) -> bool:
        return self.reached or self.t >= self.max_steps

    @property
    def reached(self) -> bool:
        return bool(self.env.reached(self.state, self.ep.goal))

    def step(self, action: np.ndarray) -> None:
        self.state, self.t = self.env.step(action), self.t + 1
        self.frame = self.env.render()


def run_delayed_episode(env: Env, ep: GoalEpisode, policy: RecedingCEM, max_steps: int,
                        latency: Latency) -> tuple[bool, int, int, float, dict[str, float]]:
    """(success, model steps, plans, plan ms, final errors) of `policy` under `latency`."""
    run, hold = _Run(env, ep, max_steps), np.zeros(len(env.spec.action_low), np.float32)
    policy.reset(ep)
    queue: deque[np.ndarray] = deque()
    launched = -latency.steps  # the model step the plan in flight was asked at
    while not run.over:
        if not queue:  # nothing to execute: wait for a plan from this frame
            queue.extend([hold] * latency.steps + list(policy.act(run.frame, run.t)))
            launched = run.t
        elif latency.overlap and len(queue) <= latency.steps and run.t - launched >= latency.steps:
            prefix = np.stack([*queue, *[hold] * (latency.steps - len(queue))])
            queue = deque([*prefix, *policy.act(run.frame, run.t, prefix)])
            launched = run.t
        run.step(queue.popleft())
    plans, ms = policy.cost()
    return run.reached, run.t, plans, ms, env.goal_errors(run.state, ep.goal)
