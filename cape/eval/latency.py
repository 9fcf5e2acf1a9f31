"""The episode loop of `cape eval mpc`, and `--latency-steps D`: what a plan that takes D model steps costs a
robot, blocking or not.

The simulator runs on while the planner works, as a robot does (`cape_client.mpc.PlanLatency`, the schedule the
runners play too): blocking, the robot holds still (zero actions, what PushT's and the arm's relative actions
mean) for the D steps of every plan; overlapping (`MPCController(overlap=True)`), it keeps executing its chunk
and plans D steps before the chunk ends, with the chunk's rest as the plan's `prefix`. D = 0 (the default) is
the usual step-synchronous protocol.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from cape_client.gif import add_frame
from cape_client.mpc import PlanLatency, play_chunks

from cape.envs import Env, Policy
from cape.eval.episodes import GoalEpisode
from cape.eval.policies import RecedingCEM

__all__ = ["PlanLatency", "play_episode", "run_delayed_episode"]

NO_LATENCY = PlanLatency()  # the usual protocol: the world waits for every plan


def play_episode(env: Env, ep: GoalEpisode, policy: Policy, max_steps: int, latency: PlanLatency = NO_LATENCY,
                 frames: list[np.ndarray] | None = None) -> tuple[bool, int, Any]:
    """(reached, model steps, final state) of `policy` from the episode's start; `frames` collects current | goal
    frames. Only a policy that takes a prefix (`RecedingCEM`) can play an overlapping latency."""
    now = {"state": env.set_state(ep.start), "frame": env.render()}
    policy.reset(ep)
    add_frame(frames, now["frame"], ep.goal_frame)

    def step(action: np.ndarray) -> bool:
        now["state"] = env.step(action)
        now["frame"] = env.render()
        add_frame(frames, now["frame"], ep.goal_frame)
        return bool(env.reached(now["state"], ep.goal))

    def act(t: int, prefix: np.ndarray | None) -> np.ndarray:
        if prefix is None:
            return policy.act(now["frame"], t)
        return policy.act(now["frame"], t, prefix)  # type: ignore[call-arg]

    steps = 0
    if not env.reached(now["state"], ep.goal):
        steps = play_chunks(act, step, latency, np.zeros(len(env.spec.action_low), np.float32), max_steps)
    return bool(env.reached(now["state"], ep.goal)), steps, now["state"]


def run_delayed_episode(env: Env, ep: GoalEpisode, policy: RecedingCEM, max_steps: int,
                        latency: PlanLatency) -> tuple[bool, int, int, float, dict[str, float]]:
    """(success, model steps, plans, plan ms, final errors) of `policy` under `latency`."""
    reached, steps, state = play_episode(env, ep, policy, max_steps, latency)
    plans, ms = policy.cost()
    return reached, steps, plans, ms, env.goal_errors(state, ep.goal)

