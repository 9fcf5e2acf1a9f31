"""`MPCController`: closed-loop planning for a robot loop, one call per control step.

    controller = MPCController(client, goal_image, replan_every=1, horizon=5, samples=300, seed=0)
    while running:
        robot.send(controller.act(camera.read()))    # (A,) raw units

Every `replan_every` steps it plans from the current frame (asking the server for exactly that many
actions), queues them and hands one out per `act()`. The server is stateless, so the warm start travels in
the request: the previous plan (H x A, raw units) shifted by the steps executed since, its tail padded with
zeros (`pad="zero"`, the default: raw zero, which is the CEM prior's mean when actions are zero-mean, and
"hold still" for relative actions such as PushT's), with its own last row (`pad="last"`), or with a vector
you give (e.g. your data's action mean).

The closed-loop protocol's rules live here too, torch-free, so that `cape eval mpc` (in process) and a
runner that has only this package (clients/pusht/run.py) play one protocol: `plan_schedule` (the shrinking
horizon), `plan_seed` (one planner seed per episode and step) and `success_rate`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from cape_client.client import AsyncCapeClient, CapeClient
from cape_client.images import ImageLike, image_bytes
from cape_client.results import PlanResult

Pad = Literal["zero", "last"] | Sequence[float] | np.ndarray


def plan_schedule(horizon: int, execute: int, shrink: bool, goal_steps: int, t: int) -> tuple[int, int]:
    """(horizon, steps to execute) of the plan made at model step t: plan `horizon` actions, shrunk with
    `shrink` to the steps left to a goal `goal_steps` ahead (at least 1), and execute up to `execute`."""
    planned = max(1, min(horizon, goal_steps - t)) if shrink else horizon
    return planned, min(execute, planned)


def plan_seed(seed: int, episode: int, t: int) -> int:
    """The planner seed of model step t of episode `episode` in a run seeded `seed`: reruns give the same plans."""
    return int(np.random.SeedSequence([seed, episode, t]).generate_state(1)[0])


def success_rate(successes: Sequence[bool], mask: Sequence[bool] | None = None) -> float:
    """% of the episodes in `mask` (all when None) that succeeded; NaN when none is picked."""
    keep = mask if mask is not None else [True] * len(successes)
    picked = [s for s, m in zip(successes, keep, strict=True) if m]
    return 100.0 * float(np.mean(picked)) if picked else float("nan")


def nan_to_none(value: Any) -> Any:
    """`value` with every non-finite float (a `success_rate` over an empty subset) as None, through dicts,
    lists and tuples: JSON has null, not NaN."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [nan_to_none(v) for v in value]
    return value


def shift_plan(plan: np.ndarray, executed: int, horizon: int | None = None, pad: Pad = "zero") -> np.ndarray:
    """(H, A) raw plan -> (horizon, A) warm start: drop the `executed` first rows, then cut or pad to `horizon`
    (default: H). `pad`: "zero" (raw zeros), "last" (the plan's last row) or an (A,) vector, e.g. the
    action mean, which is the CEM prior's mean mu^0 = 0 in normalised units."""
    plan = np.asarray(plan, dtype=np.float32)
    if plan.ndim != 2 or plan.shape[0] == 0:
        raise ValueError(f"plan must be (H, A) with H >= 1, got shape {plan.shape}")
    if executed < 0:
        raise ValueError(f"executed must be >= 0, got {executed}")
    horizon = plan.shape[0] if horizon is None else horizon
    rest = plan[executed : executed + horizon]
    tail = np.repeat(_fill(plan, pad)[None], horizon - rest.shape[0], axis=0)
    return np.concatenate([rest, tail]).astype(np.float32)


def _fill(plan: np.ndarray, pad: Pad) -> np.ndarray:
    if isinstance(pad, str):
        if pad not in ("zero", "last"):
            raise ValueError(f"pad must be 'zero', 'last' or an (A,) vector, got {pad!r}")
        return plan[-1] if pad == "last" else np.zeros(plan.shape[1], dtype=np.float32)
    fill = np.asarray(pad, dtype=np.float32)
    if fill.shape != (plan.shape[1],):
        raise ValueError(f"pad vector has shape {fill.shape}, expected ({plan.shape[1]},)")
    return fill


class _MPCState:
    """What both controllers share: the goal, the queue of planned actions and the warm start."""

    def __init__(self, client: CapeClient | AsyncCapeClient, goal: ImageLike, replan_every: int,
                 horizon: int | None, pad: Pad, warm_start: bool, options: dict[str, Any]) -> None:
        if replan_every < 1 or (horizon is not None and replan_every > horizon):
            raise ValueError(f"replan_every={replan_every} must be in 1..horizon ({horizon})")
        if clash := {"steps", "warm_start", "image", "goal"} & options.keys():
            raise TypeError(f"MPCController sets {sorted(clash)} itself (steps = replan_every)")
        if isinstance(pad, str) and pad not in ("zero", "last"):  # vectors are checked against A at first use
            raise ValueError(f"pad must be 'zero', 'last' or an (A,) vector, got {pad!r}")
        self.client, self.replan_every, self.horizon = client, replan_every, horizon
        self.pad, self.use_warm_start, self.options = pad, warm_start, options
        self.set_goal(goal)
        self.reset()

    def set_goal(self, goal: ImageLike) -> None:
        """Encode the goal once: the same bytes every step also hit the server's goal cache."""
        self.goal = image_bytes(goal, self.client.encoder.fmt, quality=self.client.encoder.quality, field="goal")

    def reset(self, goal: ImageLike | None = None) -> None:
        """Forget the queue and the previous plan (a new episode); optionally a new goal."""
        if goal is not None:
            self.set_goal(goal)
        self.queue: deque[np.ndarray] = deque()
        self.last: PlanResult | None = None  # the latest plan, with its timings
        self.executed = 0  # actions of `last` handed out so far
        self.plans = 0
        self.replanned = False  # whether the latest act() asked the server

    def warm_start(self) -> np.ndarray | None:
        """The next request's warm start: the previous plan shifted by the executed steps."""
        if self.last is None or not self.use_warm_start:
            return None
        return shift_plan(self.last.plan, self.executed, self.horizon, self.pad)

    def _request(self) -> dict[str, Any]:
        return {"horizon": self.horizon, "steps": self.replan_every, "warm_start": self.warm_start(),
                **self.options}

    def _accept(self, result: PlanResult) -> None:
        self.last, self.executed, self.plans = result, 0, self.plans + 1
        self.queue = deque(np.asarray(result.actions, dtype=np.float32))

    def _pop(self) -> np.ndarray:
        self.executed += 1
        return self.queue.popleft()


class MPCController(_MPCState):
    """Closed-loop MPC through a `CapeClient`: `act(frame) -> (A,)` raw units; `reset()` between episodes.

    `plan_options` are the wire's plan knobs (samples, iterations, elites, seed, bounds, cost, space).
    """

    client: CapeClient

    def __init__(self, client: CapeClient, goal: ImageLike, replan_every: int = 1, horizon: int | None = None, *,
                 pad: Pad = "zero", warm_start: bool = True, **plan_options: Any) -> None:
        super().__init__(client, goal, replan_every, horizon, pad, warm_start, plan_options)

    def act(self, frame: ImageLike) -> np.ndarray:
        self.replanned = not self.queue
        if self.replanned:
            self.replan(frame)
        return self._pop()

    def replan(self, frame: ImageLike) -> PlanResult:
        """Plan now from `frame` (also usable to force a replan, e.g. after a disturbance)."""
        result = self.client.plan(frame, self.goal, **self._request())
        self._accept(result)
        return result


class AsyncMPCController(_MPCState):
    """`MPCController` over an `AsyncCapeClient`: `await controller.act(frame)`."""

    client: AsyncCapeClient

    def __init__(self, client: AsyncCapeClient, goal: ImageLike, replan_every: int = 1,
                 horizon: int | None = None, *, pad: Pad = "zero", warm_start: bool = True,
                 **plan_options: Any) -> None:
        super().__init__(client, goal, replan_every, horizon, pad, warm_start, plan_options)

    async def act(self, frame: ImageLike) -> np.ndarray:
        self.replanned = not self.queue
        if self.replanned:
            await self.replan(frame)
        return self._pop()

    async def replan(self, frame: ImageLike) -> PlanResult:
        result = await self.client.plan(frame, self.goal, **self._request())
        self._accept(result)
        return result
