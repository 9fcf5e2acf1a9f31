"""The methods `cape eval mpc` plays on the same goal episodes: CAPE's MPC, the oracle ceiling, the replay.

Each is a `Policy` of the one episode loop (cape_client.episode, the runners' too): `reset(ep, goal)`, then
`act(frame, t, prefix)` -> the next actions to execute (k, A) in the environment's units, from the current frame
and model step t. The oracle sees the true state through the environment it is given; CAPE sees pixels only.
The scripted baselines are the environment's own (`Env.baselines`, e.g. cape/envs/pusht/env.py).

- `LocalPolicy`: CEM on CAPE's predictions in process, receding horizon (plan H, execute m, replan), warm
  starts; the runners' `cape_client.runner.RemotePolicy` plans the same through the HTTP API.
- `OracleMPC`: the same CEM schedule with the real simulator as its world model and the success test's
  terms as its cost (`Env.goal_distance`): how far CEM itself can go on the protocol (the ceiling).
- `Replay`: the recorded actions (a check of the protocol, ~100 %).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from cape_client.mpc import PLANNER_EXECUTE, after_prefix, plan_schedule, plan_seed
from cape_client.wire import PLANNER_NAMES

from cape.envs import Baseline, Env, EnvSpec
from cape.errors import CapeInputError
from cape.eval.episodes import GOAL_STEPS, GoalEpisode
from cape.model import CapeModel
from cape.plan.cem import COST_MODES, DEFAULTS, Bounds, CEMConfig, cem_loop, goal_tokens, plan
from cape.plan.costs import check_declared, space_horizon
from cape.plan.inverse import plan_inverse

__all__ = ["PLANNERS", "InversePolicy", "LocalPolicy", "MPCOptions", "OracleMPC", "Planner", "RecedingCEM", "Replay",
           "make_policy", "spec_bounds"]


@dataclass(frozen=True)
class MPCOptions:
    """Receding-horizon CEM: plan H actions, execute m of them, replan from the new frame. The CEM knobs
    default to the planner's (`cape.plan.cem.DEFAULTS`)."""

    horizon: int = DEFAULTS.horizon
    execute: int = 5  # m: actions executed per plan
    shrink: bool = True  # plan horizon = steps left to the goal's `goal_steps` (at least 1)
    cost: str = DEFAULTS.cost  # a cost mode (cape.plan.costs): "final", last predicted step; "all", every step
    samples: int = DEFAULTS.samples
    elites: int = DEFAULTS.elites
    iterations: int = DEFAULTS.iterations
    init_std: float = DEFAULTS.init_std  # sigma^0 in normalised action units
    bf16: bool = False  # the weights cast to bf16 (`CapeModel.cast`): `cape eval mpc` loads the model so
    warm_start: bool = True  # start each plan from the previous mean, shifted by the executed steps
    # a cost space (cape.plan.costs): cosine before the projection head ("latent"), in its space
    # ("projected", the paper's), or the state head's features ("state")
    space: str = DEFAULTS.space
    goal_steps: int = GOAL_STEPS  # how far ahead the goal is, in model steps (the shrinking horizon's end)
    planner: str = "cem"  # a name in PLANNERS: CEM on the decoder's predictions, or the inverse head's proposal

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise CapeInputError(f"planner={self.planner!r}: expected one of {sorted(PLANNERS)}", "planner")

    def label(self) -> str:
        if self.planner != "cem":
            return f"{self.planner} H={self.horizon} m={self.execute} shrink={'on' if self.shrink else 'off'}"
        return (f"H={self.horizon} m={self.execute} shrink={'on' if self.shrink else 'off'} cost={self.cost} "
                f"space={self.space}")

    def schedule(self, t: int) -> tuple[int, int]:
        """(horizon, steps to execute) of the plan made at model step t."""
        return plan_schedule(self.horizon, self.execute, self.shrink, self.goal_steps, t)


class Replay(Baseline):
    """The recorded actions, then holding still."""

    def scripted(self, frame: np.ndarray, t: int) -> np.ndarray:
        recorded = self.ep.recorded
        return recorded[t:] if t < len(recorded) else np.zeros((1, recorded.shape[1]), np.float32)


def spec_bounds(spec: EnvSpec) -> Bounds:
    """The environment's action range as the planner's bounds (raw units)."""
    return Bounds(spec.action_low, spec.action_high)


class RecedingCEM:
    """What CAPE's MPC and the oracle share: the plan schedule, warm starts and per-step seeds. The planner seed's
    episode is the count of `reset`s (`cape eval mpc` plays its episodes in order, as a runner's file indexes them)."""

    def __init__(self, opts: MPCOptions, seed: int) -> None:
        self.opts, self.seed, self.episode = opts, seed, -1

    def reset(self, ep: GoalEpisode, goal: np.ndarray) -> None:
        self.mean: torch.Tensor | None = None
        self.plans, self.ms, self.episode = 0, 0.0, self.episode + 1
        self.ep = ep

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray:
        """The actions to execute from model step t's frame; with `prefix` (P, A) raw, those after the prefix
        the robot executes first (the plan then starts at step t + P)."""
        t0 = time.perf_counter()
        cfg = self.config(t + (0 if prefix is None else len(prefix)), self.room(prefix))
        actions, mean = self.plan(frame, cfg, self._seed(t), self._warm_start(cfg.horizon), prefix)
        self.mean, self.executed = mean, actions.shape[0]
        self.plans, self.ms = self.plans + 1, self.ms + 1000 * (time.perf_counter() - t0)
        return actions

    def plan(self, frame: np.ndarray, cfg: CEMConfig, seed: int, warm: torch.Tensor | None,
             prefix: np.ndarray | None = None) -> tuple[np.ndarray, torch.Tensor]:
        """-> actions to execute (m, A) raw, and the final mean (H, A) normalised."""
        raise NotImplementedError

    def room(self, prefix: np.ndarray | None) -> int | None:
        """The most steps a plan after `prefix` may have (None: no limit but the options')."""
        return None

    def config(self, t: int, room: int | None = None) -> CEMConfig:
        o = self.opts
        horizon, steps = o.schedule(t)
        if room is not None:
            horizon, steps = after_prefix(horizon, steps, room)
        return CEMConfig(horizon=horizon, samples=o.samples, elites=o.elites, iterations=o.iterations,
                         steps=steps, init_std=o.init_std, cost=o.cost, space=o.space)

    def cost(self) -> tuple[int, float]:
        return self.plans, self.ms

    def _warm_start(self, horizon: int) -> torch.Tensor | None:
        """The previous mean shifted by the executed steps, zero-padded (the prior's mean) to `horizon`."""
        if self.mean is None or not self.opts.warm_start:
            return None
        rest = self.mean[self.executed:self.executed + horizon]
        pad = torch.zeros(horizon - len(rest), rest.shape[1])
        return torch.cat([rest, pad])[None]

    def _seed(self, t: int) -> int:
        return plan_seed(self.seed, self.episode, t)


class LocalPolicy(RecedingCEM):
    """CEM on CAPE's predictions, in process: plan from the current frame to the goal frame, execute m, replan."""

    def __init__(self, model: CapeModel, opts: MPCOptions, seed: int, bounds: Bounds | None = None) -> None:
        super().__init__(opts, seed)
        # `cape eval mpc` passes the environment's action range (`spec_bounds`); None: the planner's default
        self.model, self.bounds = model, bounds

    def reset(self, ep: GoalEpisode, goal: np.ndarray) -> None:
        super().reset(ep, goal)
        with torch.no_grad():
            goal_ctx = self.model.context(torch.from_numpy(goal[None]))
            self.goal = goal_tokens(self.model, goal_ctx, self.opts.space)

    def plan(self, frame: np.ndarray, cfg: CEMConfig, seed: int, warm: torch.Tensor | None,
             prefix: np.ndarray | None = None) -> tuple[np.ndarray, torch.Tensor]:
        with torch.no_grad():
            ctx = self.model.context(torch.from_numpy(frame[None]))
        fixed = None if prefix is None else self.model.normalize_actions(torch.from_numpy(prefix).float())[None]
        actions, info = plan(self.model, ctx, self.goal, cfg, bounds=self.bounds, seeds=[seed], warm_start=warm,
                             prefix=fixed)
        return actions[0].numpy(), info.mean[0]

    def room(self, prefix: np.ndarray | None) -> int | None:
        """What the cost space can predict, less the prefix."""
        return None if prefix is None else space_horizon(self.model.config, self.opts.space) - len(prefix)


class InversePolicy:
    """The inverse head's proposal (`cape.plan.inverse`) from the current frame to the goal frame, in process: the
    receding-horizon schedule's h and m (h capped at the model's horizon), no search."""

    def __init__(self, model: CapeModel, opts: MPCOptions, seed: int, bounds: Bounds | None = None) -> None:
        self.model, self.opts, self.bounds = model, opts, bounds  # seed: unused, nothing is sampled

    def reset(self, ep: GoalEpisode, goal: np.ndarray) -> None:
        self.plans, self.ms = 0, 0.0
        with torch.no_grad():
            self.goal = self.model.context(torch.from_numpy(goal[None]))

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray:
        if prefix is not None:
            raise CapeInputError("the inverse planner proposes from the current frame only, not after a prefix "
                                 "(fix: play it without an overlapping --latency-steps)", "prefix")
        t0 = time.perf_counter()
        horizon, steps = self.opts.schedule(t)
        h = min(horizon, self.model.config.horizon)
        with torch.no_grad():
            actions, _ = plan_inverse(self.model, self.model.context(torch.from_numpy(frame[None])), self.goal, h,
                                      bounds=self.bounds)
        self.plans, self.ms = self.plans + 1, self.ms + 1000 * (time.perf_counter() - t0)
        return actions[0, :steps].numpy()

    def cost(self) -> tuple[int, float]:
        return self.plans, self.ms


@dataclass(frozen=True)
class Planner:
    """A planner `cape eval mpc --planner` can play: its policy class, and its m when none is given (None: the
    environment's, else `MPCOptions.execute`)."""

    policy: type[LocalPolicy] | type[InversePolicy]
    execute: int | None = None


PLANNERS: dict[str, Planner] = {"cem": Planner(LocalPolicy),
                                "inverse": Planner(InversePolicy, execute=PLANNER_EXECUTE["inverse"])}
check_declared("cape_client.wire.PlannerName", PLANNER_NAMES, PLANNERS)


def make_policy(model: CapeModel, opts: MPCOptions, seed: int,
                bounds: Bounds | None = None) -> LocalPolicy | InversePolicy:
    """The policy of `opts.planner` on `model`."""
    return PLANNERS[opts.planner].policy(model, opts, seed, bounds)


class OracleMPC(RecedingCEM):
    """CAPE's CEM schedule with the real simulator as the world model and `Env.goal_distance` as the cost.

    Candidates live in units of `scale` (default: half the largest action bound; PushT: 40 px, so
    sigma^0 = init_std * 40 px), bounded by the environment's action range as CAPE's. Each candidate is
    rolled out from the true current state (`Env.advance`; PushT: ~0.7 ms per model step), so it runs with
    fewer samples and iterations than CAPE (its options say which).
    """

    def __init__(self, env: Env, world: Env, opts: MPCOptions, seed: int, scale: float | None = None) -> None:
        super().__init__(opts, seed)
        spec = env.spec
        self.env, self.world = env, world
        self.low, self.high = torch.tensor(spec.action_low), torch.tensor(spec.action_high)
        self.scale = scale or max(map(abs, (*spec.action_low, *spec.action_high))) / 2

    def plan(self, frame: np.ndarray, cfg: CEMConfig, seed: int, warm: torch.Tensor | None,
             prefix: np.ndarray | None = None) -> tuple[np.ndarray, torch.Tensor]:
        if prefix is not None:
            raise NotImplementedError("the oracle plans from the true state now; it takes no prefix")
        start = self.env.state()
        mu = warm if warm is not None else torch.zeros(1, cfg.horizon, len(self.low))
        box = (self.low / self.scale, self.high / self.scale)
        mean, _, _ = cem_loop(lambda cand: self._costs(start, cand, cfg), mu, cfg, [seed], box)
        raw = (mean[0] * self.scale).clamp(self.low, self.high).numpy()
        return raw[: cfg.steps or cfg.horizon], mean[0]

    def _costs(self, start: Any, cand: torch.Tensor, cfg: CEMConfig) -> torch.Tensor:
        """cand (1, N, H, A) in `scale` units -> (1, N) goal distance at the last step (or mean over steps)."""
        out = torch.empty(cand.shape[:2])
        for n, seq in enumerate((cand[0] * self.scale).numpy().astype(np.float64)):
            state, costs = self.world.set_state(start), []
            for action in seq:
                state = self.world.advance(action)
                costs.append(self.world.goal_distance(state, self.ep.goal))
            out[0, n] = float(COST_MODES[cfg.cost].reduce(np.asarray(costs)))
        return out
