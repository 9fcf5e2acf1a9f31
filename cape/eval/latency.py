"""`cape eval mpc --latency-steps D`: what a plan that takes D model steps costs a robot, blocking or not.

The simulator runs on while the planner works, as a robot does (`cape_client.mpc.PlanLatency`, the schedule the
runners play too): blocking, the robot holds still (zero actions, what PushT's and the arm's relative actions
mean) for the D steps of every plan; overlapping (`MPCController(overlap=True)`), it keeps executing its chunk
and plans D steps before the chunk ends, with the chunk's rest as the plan's `prefix`.
"""

from __future__ import annotations

import numpy as np
from cape_client.mpc import PlanLatency, play_chunks

from cape.envs import Env
from cape.eval.episodes import GoalEpisode
from cape.eval.policies import RecedingCEM

__all__ = ["PlanLatency", "run_delayed_episode"]


def run_delayed_episode(env: Env, ep: GoalEpisode, policy: RecedingCEM, max_steps: int,
                        latency: PlanLatency) -> tuple[bool, int, int, float, dict[str, float]]:
    """(success, model steps, plans, plan ms, final errors) of `policy` under `latency`."""
    now = {"state": env.set_state(ep.start), "frame": env.render()}
    policy.reset(ep)

    def step(action: np.ndarray) -> bool:
        now["state"] = env.step(action)
        now["frame"] = env.render()
        return bool(env.reached(now["state"], ep.goal))

    steps = 0
    if not env.reached(now["state"], ep.goal):
        steps = play_chunks(lambda t, prefix: policy.act(now["frame"], t, prefix), step, latency,
                            np.zeros(len(env.spec.action_low), np.float32), max_steps)
    plans, ms = policy.cost()
    return bool(env.reached(now["state"], ep.goal)), steps, plans, ms, env.goal_errors(now["state"], ep.goal)
