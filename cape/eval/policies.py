"""The methods `cape eval mpc` plays on the same goal episodes: CAPE's MPC, the oracle ceiling, baselines.

Each returns the next actions to execute (k, 2) in workspace px, from the current frame and model step t.
Baselines and the oracle see the true state through the simulator they are given; CAPE sees pixels only.

- `CapeMPC`: CEM on CAPE's predictions, receding horizon (plan H, execute m, replan), warm starts.
- `OracleMPC`: the same CEM schedule with the real simulator as its world model and the success test's
  terms as its cost: how far CEM itself can go on the protocol (the ceiling).
- `StraightToGoal`: the pusher straight to the goal's pusher position; `PrivilegedPusher`: the data
  generator's goal-directed push, steered by the true block and goal poses; `DoNothing`; `Replay` (the
  recorded actions: a check of the protocol, ~100 %).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from cape.data.pusht import MAX_MOVE, clipped_move
from cape.eval.episodes import GOAL_STEPS, GoalEpisode
from cape.model import CapeModel
from cape.plan.cem import COST_MODES, DEFAULTS, Bounds, CEMConfig, cem_loop, goal_tokens, plan
from cape.sim.pusht import SUCCESS_ANGLE, SUCCESS_POS, T_COM, PushTSim, PushTState, angle_diff, block_points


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

    def label(self) -> str:
        return (f"H={self.horizon} m={self.execute} shrink={'on' if self.shrink else 'off'} cost={self.cost} "
                f"space={self.space}")

    def schedule(self, t: int) -> tuple[int, int]:
        """(horizon, steps to execute) of the plan made at model step t."""
        horizon = max(1, min(self.horizon, self.goal_steps - t)) if self.shrink else self.horizon
        return horizon, min(self.execute, horizon)


class Policy(Protocol):
    def reset(self, ep: GoalEpisode) -> None: ...

    def act(self, frame: np.ndarray, t: int) -> np.ndarray: ...

    def cost(self) -> tuple[int, float]: ...  # plans made and their total ms in this episode


class _Baseline:
    """Baselines see the true state through the simulator they are given; they cost no planning."""

    def __init__(self, sim: PushTSim) -> None:
        self.sim = sim
        self.ep: GoalEpisode | None = None

    def reset(self, ep: GoalEpisode) -> None:
        self.ep = ep

    def cost(self) -> tuple[int, float]:
        return 0, 0.0


class DoNothing(_Baseline):
    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        return np.zeros((1, 2), np.float32)


class StraightToGoal(_Baseline):
    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        return clipped_move(self.sim.state().agent, self.ep.goal.agent)[None].astype(np.float32)


class Replay(_Baseline):
    """The recorded actions, then holding still."""

    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        return self.ep.recorded[t:] if t < len(self.ep.recorded) else np.zeros((1, 2), np.float32)


class PrivilegedPusher(_Baseline):
    """The generator's goal-directed push (cape.data.pusht), closed loop on the true poses: get behind the
    block's centre of mass on the line to the goal's, going round the block rather than through it, push
    along that line, then drive the pusher to the goal's pusher position. Like the generator, it does not
    steer the angle."""

    standoff = 95.0  # px behind the centre of mass: just outside the T (its far points are ~75 px out)
    clearance = 85.0  # px: a path passing closer than this to the centre of mass goes round
    near = 8.0  # px: block close enough, go for the pusher's goal
    speed = 40.0  # px per model step while pushing, inside the generator's 15-50

    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        s, g = self.sim.state(), self.ep.goal
        com, goal_com = block_centre(s), block_centre(g)
        delta = goal_com - com
        dist = float(np.linalg.norm(delta))
        if dist < self.near:
            return clipped_move(s.agent, g.agent)[None].astype(np.float32)
        direction = delta / dist
        contact = com - self.standoff * direction
        rel = com - s.agent
        along, across = float(np.dot(rel, direction)), abs(float(rel[0] * direction[1] - rel[1] * direction[0]))
        if across < 20.0 and 0.0 < along < self.standoff + 10.0:  # behind the block, on the line: push
            return (min(self.speed, dist) * direction)[None].astype(np.float32)
        return clipped_move(s.agent, self._waypoint(s.agent, com, contact))[None].astype(np.float32)

    def _waypoint(self, agent: np.ndarray, com: np.ndarray, contact: np.ndarray) -> np.ndarray:
        """`contact`, or, when the straight path would hit the block, a point up to 60° further round a
        circle about the block, towards the contact's side."""
        seg = contact - agent
        u = float(np.clip(np.dot(com - agent, seg) / max(float(np.dot(seg, seg)), 1e-9), 0.0, 1.0))
        if np.linalg.norm(agent + u * seg - com) >= self.clearance:
            return contact
        here = np.arctan2(*(agent - com)[::-1])
        there = np.arctan2(*(contact - com)[::-1])
        turn = float(np.clip((there - here + np.pi) % (2 * np.pi) - np.pi, -np.pi / 3, np.pi / 3))
        return com + 1.1 * self.standoff * np.array([np.cos(here + turn), np.sin(here + turn)])


def block_centre(state: PushTState) -> np.ndarray:
    """The block's centre of mass in workspace px (its pose is the T's origin, on the bar's top edge)."""
    return block_points(state.block[None], np.array([state.angle]), np.array([T_COM]))[0, 0]


class RecedingCEM:
    """What CAPE's MPC and the oracle share: the plan schedule, warm starts and per-step seeds."""

    def __init__(self, opts: MPCOptions, seed: int) -> None:
        self.opts, self.seed, self.episode = opts, seed, -1

    def reset(self, ep: GoalEpisode) -> None:
        self.mean: torch.Tensor | None = None
        self.plans, self.ms, self.episode = 0, 0.0, self.episode + 1
        self.ep = ep

    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        t0 = time.perf_counter()
        cfg = self.config(t)
        actions, mean = self.plan(frame, cfg, self._seed(t), self._warm_start(cfg.horizon))
        self.mean, self.executed = mean, actions.shape[0]
        self.plans, self.ms = self.plans + 1, self.ms + 1000 * (time.perf_counter() - t0)
        return actions

    def plan(self, frame: np.ndarray, cfg: CEMConfig, seed: int,
             warm: torch.Tensor | None) -> tuple[np.ndarray, torch.Tensor]:
        """-> actions to execute (m, A) raw, and the final mean (H, A) normalised."""
        raise NotImplementedError

    def config(self, t: int) -> CEMConfig:
        o = self.opts
        horizon, steps = o.schedule(t)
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
        return int(np.random.SeedSequence([self.seed, self.episode, t]).generate_state(1)[0])


class CapeMPC(RecedingCEM):
    """CEM on CAPE's predictions: plan from the current frame to the goal frame, execute m, replan."""

    def __init__(self, model: CapeModel, opts: MPCOptions, seed: int) -> None:
        super().__init__(opts, seed)
        self.model = model
        self.bounds = Bounds.symmetric(MAX_MOVE, model.config.action_dim)

    def reset(self, ep: GoalEpisode) -> None:
        super().reset(ep)
        with torch.no_grad():
            goal_ctx = self.model.context(torch.from_numpy(ep.goal_frame[None]))
            self.goal = goal_tokens(self.model, goal_ctx, self.opts.space)

    def plan(self, frame: np.ndarray, cfg: CEMConfig, seed: int,
             warm: torch.Tensor | None) -> tuple[np.ndarray, torch.Tensor]:
        with torch.no_grad():
            ctx = self.model.context(torch.from_numpy(frame[None]))
        actions, info = plan(self.model, ctx, self.goal, cfg, bounds=self.bounds, seeds=[seed], warm_start=warm)
        return actions[0].numpy(), info.mean[0]


def goal_distance(state: PushTState, goal: PushTState) -> float:
    """The success test's terms as one cost: position error / 20 px + angle error / (pi/9); < 1 is inside."""
    pos = float(np.linalg.norm(np.concatenate([state.agent - goal.agent, state.block - goal.block])))
    return pos / SUCCESS_POS + angle_diff(state.angle, goal.angle) / SUCCESS_ANGLE


class OracleMPC(RecedingCEM):
    """CAPE's CEM schedule with the real simulator as the world model and `goal_distance` as the cost.

    Candidates live in units of `scale` px (sigma^0 = init_std * scale), bounded by ±80 px as CAPE's.
    Each candidate is rolled out from the true current state (`PushTSim.advance`): ~0.7 ms per model step,
    so it runs with fewer samples and iterations than CAPE (its options say which).
    """

    def __init__(self, sim: PushTSim, world: PushTSim, opts: MPCOptions, seed: int, scale: float = 40.0) -> None:
        super().__init__(opts, seed)
        self.sim, self.world, self.scale = sim, world, scale

    def plan(self, frame: np.ndarray, cfg: CEMConfig, seed: int,
             warm: torch.Tensor | None) -> tuple[np.ndarray, torch.Tensor]:
        start = self.sim.state()
        mu = warm if warm is not None else torch.zeros(1, cfg.horizon, 2)
        limit = torch.full((2,), MAX_MOVE / self.scale)
        mean, _, _ = cem_loop(lambda cand: self._costs(start, cand, cfg), mu, cfg, [seed], (-limit, limit))
        raw = (mean[0] * self.scale).clamp(-MAX_MOVE, MAX_MOVE).numpy()
        return raw[: cfg.steps or cfg.horizon], mean[0]

    def _costs(self, start: PushTState, cand: torch.Tensor, cfg: CEMConfig) -> torch.Tensor:
        """cand (1, N, H, 2) in `scale` units -> (1, N) goal distance at the last step (or mean over steps)."""
        out = torch.empty(cand.shape[:2])
        for n, seq in enumerate((cand[0] * self.scale).numpy().astype(np.float64)):
            state, costs = self.world.set_state(start), []
            for action in seq:
                state = self.world.advance(action)
                costs.append(goal_distance(state, self.ep.goal))
            out[0, n] = float(COST_MODES[cfg.cost].reduce(np.asarray(costs)))
        return out
