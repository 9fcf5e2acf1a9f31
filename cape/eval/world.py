"""An `Env` as the episode loop's `World` (cape_client.episode): what lets `cape eval mpc` play its goal episodes
with the very loop the runners play through the HTTP API.

The loop sees frames and a success flag only; the state stays in the environment, where the baselines and the
oracle read it (`Env.state()`), and where `cape eval mpc` reads the final one for its goal errors (`state`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cape.envs import Env
from cape.envs.base import GoalEpisode

__all__ = ["EnvWorld"]


class EnvWorld:
    """`World[GoalEpisode]` on an `Env`: the episode's goal frame as rendered, exact resets, one model step."""

    def __init__(self, env: Env) -> None:
        self.env = env
        self.state: Any = None  # the environment's state after the latest start or step
        self.goal: Any = None  # the episode's goal state (the success test's)

    def goal_frame(self, ep: GoalEpisode) -> np.ndarray:
        return ep.goal_frame

    def start(self, ep: GoalEpisode) -> tuple[np.ndarray, bool]:
        self.state, self.goal = self.env.set_state(ep.start), ep.goal
        return self._seen()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        self.state = self.env.step(action)
        return self._seen()

    def _seen(self) -> tuple[np.ndarray, bool]:
        """(frame (S, S, 3) uint8, goal reached) of the state now."""
        return self.env.render(), bool(self.env.reached(self.state, self.goal))
