"""`cape eval mpc --env ENV`: closed-loop MPC in a registered environment's simulator, DINO-WM's protocol.

Each episode: a held-out trajectory generated from `--seed` (the environment's scripted policy); start = its
first state, goal = its state 5 model steps (PushT: 25 env steps at stride 5) later, goal image = that state
rendered. Success = `Env.reached(state, goal)` (PushT: position error of agent and block together < 20 px,
block angle within pi/9) at ANY model step within the budget, the episode ending there. DINO-WM tests the
final state instead; "any step" is what a robot that stops at its goal sees, and the same rule applies to
every method below.

Methods, on the same episodes: CAPE (CEM MPC with receding horizon), the environment's own baselines
(`Env.baselines`; PushT: do nothing, drive the pusher straight to the goal's pusher position with
per-dimension moves clipped to the action scale, 80 px, and the privileged pusher), and replay the 5
recorded actions (a check of the protocol itself: must be ~100 %). The block-moving subset = goals where
the task's objects move (`Env.objects_moved`; PushT: the block moves > 20 px or turns > pi/9).

Every method plays through the one episode loop, `cape_client.episode.play_episode` (the runners' too), on the
environment as its `World` (`cape.eval.world.EnvWorld`). `--latency-steps D` plays plans that take D model steps
while the simulator runs on, as a robot's would (`cape_client.mpc.PlanLatency`, the schedule the runners' flag
plays too): blocking, the robot holds still (zero actions, what PushT's and the arm's relative actions mean) for
the D steps of every plan; overlapping (`MPCController(overlap=True)`), it keeps executing its chunk and plans D
steps before the chunk ends, with the chunk's rest as the plan's `prefix`. D = 0 (the default) is the usual
step-synchronous protocol.

The command: `cape eval mpc` (cape/cli/eval_mpc.py).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
from cape_client.episode import Delay, Policy, play_episode
from cape_client.mpc import PlanLatency, success_rate

from cape.envs import Env
from cape.eval.episodes import GoalEpisode
from cape.eval.policies import LocalPolicy, MPCOptions, Replay
from cape.eval.stats import mcnemar_p
from cape.eval.world import EnvWorld
from cape.plan.cem import COST_MODES

UNPAIRED = ("do_nothing", "replay")  # baselines CAPE is not tested against: neither tries to reach the goal


@dataclass
class EpisodeResult:
    success: bool
    steps: int  # model steps executed (to success, or the budget)
    plans: int = 0
    plan_ms: float = 0.0  # planning time of the whole episode, current-frame encoding included
    # the last state's distance to the goal (`Env.goal_errors`; PushT: pusher and block px, block angle rad)
    errors: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The JSON of one episode: the errors beside the other fields, by name."""
        return {"success": self.success, "steps": self.steps, "plans": self.plans, "plan_ms": self.plan_ms,
                **self.errors}


@runtime_checkable
class Metered(Protocol):
    """A policy that reports what its plans cost in the episode (CAPE's, the oracle's): the report's plans and ms
    (none for a policy that does not, as a scripted baseline)."""

    def cost(self) -> tuple[int, float]: ...  # plans made and their total ms in this episode


NO_LATENCY = PlanLatency()  # the usual protocol: the simulator waits for every plan


def run_episode(env: Env, ep: GoalEpisode, policy: Policy[GoalEpisode], max_steps: int,
                frames: list[np.ndarray] | None = None, latency: PlanLatency = NO_LATENCY) -> EpisodeResult:
    """Play `policy` through the episode loop from the start state until the goal is reached or `max_steps` model
    steps are spent, with plans that take `latency` (holding still is zero actions); `frames` collects the GIF's
    (current | goal). Only a policy that takes a prefix (`LocalPolicy`) can play an overlapping latency."""
    world = EnvWorld(env)
    played = play_episode(world, ep, policy, max_steps, delay=Delay(latency, len(env.spec.action_low)),
                          frames=frames)
    plans, ms = policy.cost() if isinstance(policy, Metered) else (0, 0.0)
    return EpisodeResult(played.success, played.steps, plans=plans, plan_ms=ms,
                         errors=env.goal_errors(world.state, ep.goal))


# --- evaluation ----------------------------------------------------------------------------------------


@dataclass
class MethodResult:
    name: str
    error_names: tuple[str, ...]  # the environment's goal errors (`EnvSpec.error_names`)
    results: list[EpisodeResult] = field(default_factory=list)

    def picked(self, mask: Sequence[bool] | None = None) -> list[EpisodeResult]:
        """The episodes in `mask` (all of them when None). A method run on the first episodes only (the
        oracle) is scored on the first entries of `mask`."""
        keep = list(mask)[: len(self.results)] if mask is not None else [True] * len(self.results)
        return [r for r, m in zip(self.results, keep, strict=True) if m]

    def rate(self, mask: Sequence[bool] | None = None) -> float:
        return success_rate([r.success for r in self.picked(mask)])

    def mean_steps(self) -> float:
        """Mean model steps to success, over the successful episodes."""
        steps = [r.steps for r in self.results if r.success]
        return float(np.mean(steps)) if steps else float("nan")

    def ms_per_step(self) -> float:
        steps = sum(r.steps for r in self.results)
        return sum(r.plan_ms for r in self.results) / steps if steps else 0.0

    def median_errors(self, mask: Sequence[bool]) -> dict[str, float]:
        """Median final errors over the episodes in `mask`: where a method leaves the pusher and the block."""
        picked = self.picked(mask)
        return {n: float(np.median([r.errors[n] for r in picked])) if picked else float("nan")
                for n in self.error_names}

    def ms_per_plan(self) -> float:
        plans = sum(r.plans for r in self.results)
        return sum(r.plan_ms for r in self.results) / plans if plans else 0.0


def evaluate(env: Env, episodes: list[GoalEpisode], policy: Policy[GoalEpisode], name: str, max_steps: int,
             gif: tuple[int, list[np.ndarray]] | None = None) -> MethodResult:
    out = MethodResult(name, env.spec.error_names)
    for i, ep in enumerate(episodes):
        frames = gif[1] if gif is not None and gif[0] == i else None
        out.results.append(run_episode(env, ep, policy, max_steps, frames))
    print(f"  {name}: {out.rate():.1f} % of {len(episodes)} episodes", file=sys.stderr)  # progress of long runs
    return out


def baselines(env: Env, episodes: list[GoalEpisode], max_steps: int) -> dict[str, MethodResult]:
    """The environment's own baselines, then the replay of the recorded actions."""
    policies = {**env.baselines(), "replay": Replay(env)}
    return {name: evaluate(env, episodes, p, name, max_steps) for name, p in policies.items()}


def variant_grid(base: MPCOptions, spaces: Sequence[str] = ("projected", "latent")) -> list[MPCOptions]:
    """The choices the default was picked from: m in {1, H} x shrink on/off x cost final/all, then the
    other cost spaces (of `spaces`, those the model has) with the default receding-horizon options."""
    grid = [replace(base, execute=m, shrink=s, cost=c)
            for m in sorted({1, base.horizon}) for s in (True, False) for c in COST_MODES]
    grid += [replace(base, space=s) for s in spaces]
    return [v for v in grid if v != base]


def latency_runs(env: Env, episodes: list[GoalEpisode], policy: LocalPolicy, steps: int,
                 max_steps: int) -> dict[str, MethodResult]:
    """CAPE with plans that take `steps` model steps, blocking and overlapping, on the same episodes."""
    out = {}
    for latency in (PlanLatency(steps, overlap=False), PlanLatency(steps, overlap=True)):
        method = MethodResult(f"cape_{latency.name}", env.spec.error_names)
        method.results = [run_episode(env, ep, policy, max_steps, latency=latency) for ep in episodes]
        print(f"  {method.name}: {method.rate():.1f} % of {len(episodes)} episodes", file=sys.stderr)
        out[method.name] = method
    return out


# --- output ------------------------------------------------------------------------------------------


def print_latency(delayed: dict[str, MethodResult], moving: Sequence[bool]) -> None:
    for name, r in delayed.items():
        print(f"{name}: {r.rate():.1f} % (block-moving {r.rate(moving):.1f} %), mean steps to the goal "
              f"{r.mean_steps():.2f}, {r.ms_per_plan():.1f} ms/plan")
    if delayed:
        blocking, overlap = ([x.success for x in r.results] for r in delayed.values())
        print(f"overlap vs blocking: McNemar p = {mcnemar_p(overlap, blocking):.3g}")


def latency_report(delayed: dict[str, MethodResult], moving: Sequence[bool], steps: int | None) -> dict[str, Any]:
    if not delayed:
        return {}
    blocking, overlap = ([x.success for x in r.results] for r in delayed.values())
    return {"steps": steps, "mcnemar_p_overlap_vs_blocking": mcnemar_p(overlap, blocking), **{
        name: {"success_rate": r.rate(), "block_moving_success_rate": r.rate(moving), "mean_steps": r.mean_steps(),
               "plan_ms_per_plan": r.ms_per_plan(), "per_episode": [x.to_json() for x in r.results]}
        for name, r in delayed.items()}}


def paired_tests(cape: MethodResult, base: dict[str, MethodResult],
                 moving: Sequence[bool]) -> dict[str, dict[str, float]]:
    """Exact McNemar p of CAPE against each baseline that tries to reach the goal (not `UNPAIRED`, nor the
    oracle), over all episodes and the block-moving ones."""
    ours = [r.success for r in cape.results]
    out = {}
    for name in [n for n in base if n not in (*UNPAIRED, "oracle")]:
        theirs = [r.success for r in base[name].results]
        out[name] = {"all": mcnemar_p(ours, theirs),
                     "block_moving": mcnemar_p(*([x for x, m in zip(v, moving, strict=True) if m]
                                                 for v in (ours, theirs)))}
    return out

