"""The one closed-loop episode loop: a `Policy` plays a `World` from an episode's start towards its goal frame.

`cape eval mpc` (in process: cape's `LocalPolicy` on an `Env` through `cape.eval.world.EnvWorld`) and the runners
(clients/pusht/run.py, clients/metaworld/run.py: `cape_client.runner.RemotePolicy` through the HTTP API on a
simulator's `World`) play their episodes with `play_episode`, so both follow one protocol, GIFs included: the
goal is tested after every model step, the episode ends at the first success or after `max_steps` model steps,
and a plan that takes model steps (`Delay`) is played by `cape_client.mpc.play_chunks`. Torch-free, so a runner
that has only this package plays exactly what `cape eval mpc` plays.

    world = MyWorld(...)                                   # goal_frame(ep) / start(ep) / step(action)
    outcome = play_episode(world, ep, policy, max_steps=15, frames=gif_frames)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np

from cape_client.gif import add_frame
from cape_client.mpc import PlanLatency, play_chunks

__all__ = ["NO_DELAY", "Delay", "Outcome", "Policy", "World", "play_episode"]

E_contra = TypeVar("E_contra", contravariant=True)  # an episode record: whatever the world resets to
E = TypeVar("E")


class Policy(Protocol[E_contra]):
    """What plays an episode: the next actions from the current frame, one chunk per call.

    `reset(ep, goal)` starts an episode: `ep` is the world's record of it (cape's `GoalEpisode`, a runner's
    `EpisodeRecord`; baselines read the true goal state there, the HTTP planner its index, part of the planner
    seed), `goal` its goal frame (S, S, 3) uint8, given once so a planner encodes it once.

    `act(frame, t, prefix)` -> (k, A) float32, k >= 1: the actions to execute from `frame` (S, S, 3) uint8, the
    current frame at model step t (the receding-horizon schedule shrinks the plan with t, the seeds follow it).
    With `prefix` (P, A) (an overlapping `Delay` only), the robot executes those first, so the returned actions
    are those that follow them (the plan starts at step t + P); a policy that cannot plan after a prefix raises.
    """

    def reset(self, ep: E_contra, goal: np.ndarray) -> None: ...

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray: ...


class World(Protocol[E_contra]):
    """The simulator side: frames (S, S, 3) uint8 at the model's frame size, one model step per action."""

    def goal_frame(self, ep: E_contra) -> np.ndarray: ...

    def start(self, ep: E_contra) -> tuple[np.ndarray, bool]:
        """Reset to the episode's start: its frame, and whether the goal is already reached."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """One model step of `action` (A,): the new frame, and whether the goal is reached."""


@dataclass(frozen=True)
class Delay:
    """The plan latency the loop plays, and the width of the world's actions: holding still is zero moves (A,),
    what a relative action contract (PushT's, the arm's) means."""

    latency: PlanLatency
    action_dim: int


NO_DELAY = Delay(PlanLatency(), 0)  # the usual protocol: the world waits for every plan, nothing is held


@dataclass(frozen=True)
class Outcome:
    success: bool  # the goal reached at some model step within the budget (the episode ends there)
    steps: int  # model steps executed (to success, or the budget)


def play_episode(world: World[E], ep: E, policy: Policy[E], max_steps: int, *, delay: Delay = NO_DELAY,
                 frames: list[np.ndarray] | None = None) -> Outcome:
    """Play `policy` from the episode's start until the goal is reached or `max_steps` model steps are spent, with
    plans that take `delay.latency.steps` model steps, blocking or overlapping; `frames` collects the GIF frames
    (current | goal), from the start's to the last step's."""
    goal = world.goal_frame(ep)
    frame, done = world.start(ep)
    now: dict[str, Any] = {"frame": frame, "done": done}
    policy.reset(ep, goal)
    add_frame(frames, frame, goal)

    def step(action: np.ndarray) -> bool:
        now["frame"], now["done"] = world.step(action)
        add_frame(frames, now["frame"], goal)
        return bool(now["done"])

    def act(t: int, prefix: np.ndarray | None) -> np.ndarray:
        return policy.act(now["frame"], t, prefix)

    hold = np.zeros(delay.action_dim, np.float32)
    steps = 0 if done else play_chunks(act, step, delay.latency, hold, max_steps)
    return Outcome(bool(now["done"]), steps)
