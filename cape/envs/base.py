"""What an environment gives CAPE's data and evaluation commands: the `Env` protocol and its facts.

An environment is a simulator at model-step granularity (one `step` = one model action, held for the
contract's `hold_steps` simulator steps) together with what the closed-loop protocol asks of it: the success
test against a goal state, the goal errors reported per episode, whether the task's objects moved, a scripted
policy that generates training data, and its own baselines. `cape data ENV`, `cape eval mpc --env ENV` and
`cape eval ranking --env ENV` use nothing else, so a new environment is one module that implements this and
calls `cape.envs.register_env` (docs/design.md).

States are the environment's own type; all the generic code reads is `state.vector`, the (S,) float64 vector
in `EnvSpec.state_names` order that datasets record in their `state` column.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from cape_client.episode import Policy  # the one policy protocol, torch-free: the runners play it too

from cape.contract import ActionContract

STATE_VIEWS = ("full", "agent")  # `cape data ENV --state`: every state name, or the robot's own alone

__all__ = ["STATE_VIEWS", "Baseline", "DoNothing", "Env", "EnvSpec", "EnvState", "Policy", "RunnerExport", "Trajectory"]


class EnvState(Protocol):
    """An environment's state: anything with its (S,) float64 vector in `EnvSpec.state_names` order."""

    @property
    def vector(self) -> np.ndarray: ...


@dataclass(frozen=True)
class Trajectory:
    """One generated episode: T actions and the T + 1 frames and states around them."""

    frames: np.ndarray  # (T + 1, S, S, 3) uint8
    actions: np.ndarray  # (T, A) float32, in the contract's units
    states: np.ndarray  # (T + 1, state dim) float32, in `EnvSpec.state_names` order
    # the T + 1 full simulator states, for an environment whose vector does not determine its state (an arm's
    # joints, MuJoCo's velocities); None: `Env.state_from(vector)` restores a state exactly
    sim_states: tuple[Any, ...] | None = None

    def state_at(self, env: Env, i: int) -> Any:
        """The environment's state at frame `i`, exactly as it was recorded."""
        if self.sim_states is not None:
            return self.sim_states[i]
        return env.state_from(self.states[i].astype(np.float64))


GOAL_STEPS = 5  # model steps from start to goal (DINO-WM: 25 env steps at frame stride 5)


def episode_seeds(seed: int, episodes: int) -> list[np.random.SeedSequence]:
    """The seed of each generated episode: `cape data ENV --seed` and the held-out goals of `cape eval` alike."""
    return np.random.SeedSequence(seed).spawn(episodes)


@dataclass(frozen=True)
class GoalEpisode:
    """A held-out goal episode (cape.eval.episodes makes them): start and goal states, and the goal's frame."""

    start: Any  # the environment's state (`EnvState`: `.vector`)
    goal: Any
    goal_frame: np.ndarray  # (S, S, 3) the goal state rendered
    recorded: np.ndarray  # (goal_steps, A) the actions that led from start to goal
    block_moving: bool  # the task's objects move between start and goal (`Env.objects_moved`)
    frame_error: float  # max |rendered goal - recorded frame| in pixel levels (0 = identical)


@dataclass(frozen=True)
class PlanningDefaults:
    """How `cape eval mpc --env E` plans what its flags leave out: the protocol and schedule chosen on E's
    selection seed. None: the planner's own (`cape.eval.policies.MPCOptions`), or the model's cost space."""

    goal_steps: int = GOAL_STEPS
    horizon: int | None = None
    execute: int | None = None
    shrink: bool | None = None
    space: str | None = None

    def __post_init__(self) -> None:
        if self.goal_steps < 1 or any(v is not None and v < 1 for v in (self.horizon, self.execute)):
            raise ValueError(f"goal_steps={self.goal_steps}, horizon={self.horizon} and execute={self.execute} "
                             "must be >= 1")


@dataclass(frozen=True)
class EnvSpec:
    """The facts of an environment that do not depend on an instance (frame size, hold steps)."""

    title: str  # how reports name it
    generator: str  # the `generator` its datasets record in their metadata (keys cape.state.register_derived)
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_units: str
    action_relative: bool  # True: an action moves from the current pose; False: an absolute target
    action_low: tuple[float, ...]  # (A,) the actions' range: the planner's bounds and the data's
    action_high: tuple[float, ...]
    sim_hz: float  # simulator steps per second: a model step lasts hold_steps / sim_hz s
    hold_steps: int  # default simulator steps per model step (`cape data ENV --stride`)
    error_names: tuple[str, ...]  # the keys of `Env.goal_errors`, in report order
    headline_error: str  # the goal error the mpc table prints for the moving subset (one of error_names)
    # the robot's own state (what a real robot dataset records: no object poses), a subset of state_names;
    # `cape data ENV --state agent` writes only these columns
    agent_state: tuple[str, ...] = ()
    planning: PlanningDefaults = PlanningDefaults()
    # the divisor of `cape eval actions`' normalised L1 (JEPA-WM's Action Score; PushT: its 512 px workspace)
    action_scale: float = 1.0

    def __post_init__(self) -> None:
        dims = {len(self.action_names), len(self.action_low), len(self.action_high)}
        if len(dims) != 1 or not self.action_names:
            raise ValueError(f"{self.title}: action_names, action_low and action_high must be non-empty and of one "
                             f"length, got {len(self.action_names)}, {len(self.action_low)}, {len(self.action_high)}")
        if self.headline_error not in self.error_names:
            raise ValueError(f"{self.title}: headline_error {self.headline_error!r} is not one of {self.error_names}")
        if not set(self.agent_state) <= set(self.state_names):
            raise ValueError(f"{self.title}: agent_state {self.agent_state} must be among state_names "
                             f"{self.state_names}")
        if self.hold_steps < 1 or self.sim_hz <= 0:
            raise ValueError(f"{self.title}: hold_steps={self.hold_steps} must be >= 1 and sim_hz={self.sim_hz} > 0")

    def state_columns(self, view: str) -> tuple[int, ...]:
        """The state columns a dataset of `view` records: "full" every state name, "agent" the robot's own."""
        if view == "full":
            return tuple(range(len(self.state_names)))
        if view == "agent" and self.agent_state:
            return tuple(self.state_names.index(n) for n in self.agent_state)
        raise ValueError(f"{self.title}: state view {view!r} is not one of {list(STATE_VIEWS)}"
                         + ("" if self.agent_state else " (this environment names no agent state)"))

    def contract(self, hold_steps: int | None = None) -> ActionContract:
        """The action contract of the data generated with `hold_steps` (default: the spec's)."""
        hold = hold_steps or self.hold_steps
        return ActionContract(self.action_units, self.action_relative, hold, self.sim_hz / hold,
                              self.action_low, self.action_high)


@runtime_checkable
class Env(Protocol):
    """A simulator at model-step granularity, with the closed-loop protocol's tests and policies."""

    name: str  # the registry's key (`--env` choice)
    spec: EnvSpec
    image_size: int  # side of the rendered frames
    hold_steps: int  # simulator steps per model step

    def reset(self, rng: np.random.Generator) -> Any:
        """A random start state, drawn from `rng`, set in the simulator."""

    def set_state(self, state: Any) -> Any:
        """Place the simulator exactly at `state`; returns the state it landed on."""

    def state(self) -> Any: ...

    def state_from(self, vector: np.ndarray) -> Any:
        """The state of a (S,) vector in `spec.state_names` order."""

    def step(self, action: np.ndarray) -> Any:
        """Execute one model action (contract units) for `hold_steps` simulator steps; the new state."""

    def advance(self, action: np.ndarray) -> Any:
        """`step` for planners that roll the simulator out many times: the same dynamics, no extras."""

    def render(self) -> np.ndarray:
        """The current frame (image_size, image_size, 3) uint8."""

    def reached(self, state: Any, goal: Any) -> bool:
        """The success test of `state` against the goal state."""

    def goal_errors(self, state: Any, goal: Any) -> dict[str, float]:
        """The distance terms to the goal reported per episode (`spec.error_names`)."""

    def goal_distance(self, state: Any, goal: Any) -> float:
        """The success test's terms as one cost, < 1 inside the success region (the oracle's cost)."""

    def objects_moved(self, start: Any, goal: Any) -> bool:
        """Whether the task's objects (not the actuator) move between `start` and `goal` beyond the success
        test's tolerance: the episodes of the "block-moving" subset."""

    def moving_steps(self, states: np.ndarray) -> np.ndarray:
        """(T + 1, S) state vectors of one episode -> (T,) bool: the task's objects move in that step."""

    def scripted_episode(self, seed: np.random.SeedSequence | int, steps: int) -> Trajectory:
        """One episode of the scripted data policy from a random start: what `cape data ENV` records."""

    def straight_line(self, start: Any, goal: Any, steps: int) -> np.ndarray:
        """(steps, A) the straight-to-goal baseline's actions, played open loop from `start`."""

    def baselines(self) -> dict[str, Policy]:
        """The environment's own scripted policies for `cape eval mpc`, by report name (do nothing first)."""


@runtime_checkable
class RunnerExport(Protocol):
    """An environment whose held-out episodes a runner outside cape replays (`cape eval episodes --env`):
    what the file holds beyond what `cape eval episodes` writes for every environment (the seeds, goal steps,
    budget, hold steps, planner seed rule)."""

    episodes_format: str  # the file's `format`, versioned: "cape.<env>-episodes/<n>"

    def runner_protocol(self) -> dict[str, Any]:
        """The environment's protocol entries: the simulator the runner drives (`env`) and the success rule."""

    def runner_episode(self, ep: GoalEpisode) -> dict[str, Any]:
        """The episode's start and goal in the form the runner resets its simulator to (checked here)."""


class Baseline:
    """A scripted `Policy` (cape_client.episode): it sees the true state through the environment it is given (the
    goal's in `self.ep`) and costs no planning. It acts from the state now, so it takes no prefix (an overlapping
    latency is CAPE's alone). A subclass says what to do in `scripted`."""

    def __init__(self, env: Env) -> None:
        self.env = env
        self.ep: GoalEpisode | None = None

    def reset(self, ep: GoalEpisode, goal: np.ndarray) -> None:
        self.ep = ep

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray:
        if prefix is not None:
            raise NotImplementedError(f"{type(self).__name__} acts from the true state now; it takes no prefix")
        return self.scripted(frame, t)

    def scripted(self, frame: np.ndarray, t: int) -> np.ndarray:
        """(k, A) the next actions at model step t, from the true state (`self.env.state()`)."""
        raise NotImplementedError


class DoNothing(Baseline):
    """Zero actions: holding still, for a relative action contract."""

    def scripted(self, frame: np.ndarray, t: int) -> np.ndarray:
        return np.zeros((1, len(self.env.spec.action_names)), np.float32)
