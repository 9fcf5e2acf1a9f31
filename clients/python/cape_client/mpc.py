"""`MPCController`: closed-loop planning for a robot loop, one call per control step.

    controller = MPCController(client, goal_image, replan_every=1, horizon=5, samples=300, seed=0)
    while running:
        robot.send(controller.act(camera.read()))    # (A,) raw units

Every `replan_every` steps it plans from the current frame (asking the server for exactly that many
actions), queues them and hands one out per `act()`. With `overlap=True` the robot never waits after the
first plan: while the queue still holds the actions of the next `overlap_steps` control steps (default: as many
as the recent plans took, from the measured plan latency and control period), it asks for the next chunk in
the background, from the newest frame, with the queued actions as the plan's `prefix`; the new chunk takes over
when they are spent and starts from where they leave the robot. The server is stateless, so the warm start travels in
the request: the previous plan (H x A, raw units) shifted by the steps executed since, its tail padded with
zeros (`pad="zero"`, the default: raw zero, which is the CEM prior's mean when actions are zero-mean, and
"hold still" for relative actions such as PushT's), with its own last row (`pad="last"`), or with a vector
you give (e.g. your data's action mean).

The closed-loop protocol's rules live here too, torch-free, so that `cape eval mpc` (in process) and a
runner that has only this package (clients/pusht/run.py) play one protocol: `plan_schedule` (the shrinking
horizon), `plan_seed` (one planner seed per episode and step) and `success_rate`.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from cape_client.client import AsyncCapeClient, CapeClient
from cape_client.images import ImageLike, image_bytes
from cape_client.results import PlanResult

Pad = Literal["zero", "last"] | Sequence[float] | np.ndarray


# m, actions executed per plan, of a planner that plays best with another than the loop's default: the inverse
# head re-proposed after every step (36 % against 29 % with m = 5 on PushT's selection goals, docs/evaluation.md)
PLANNER_EXECUTE: dict[str, int] = {"inverse": 1}


def plan_schedule(horizon: int, execute: int, shrink: bool, goal_steps: int, t: int) -> tuple[int, int]:
    """(horizon, steps to execute) of the plan made at model step t: plan `horizon` actions, shrunk with
    `shrink` to the steps left to a goal `goal_steps` ahead (at least 1), and execute up to `execute`."""
    planned = max(1, min(horizon, goal_steps - t)) if shrink else horizon
    return planned, min(execute, planned)


def after_prefix(horizon: int, steps: int, room: int) -> tuple[int, int]:
    """(horizon, steps) of a plan that follows a prefix: the horizon within the `room` the cost space has left
    after the prefix (at least 1), and at most that many steps to execute."""
    horizon = max(1, min(horizon, room))
    return horizon, min(steps, horizon)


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


@dataclass(frozen=True)
class PlanLatency:
    """A plan that takes `steps` model steps while the world runs on: blocking, the robot holds still for them;
    with `overlap`, it plans during its chunk's last `steps` actions, with them as the plan's prefix (padded
    with holds when the chunk is shorter), so the next chunk is ready when the current one ends. The first plan
    of an episode has nothing to overlap and blocks. `steps` 0 is the usual step-synchronous protocol."""

    steps: int = 0
    overlap: bool = False

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"latency steps={self.steps}: must be >= 0 model steps")

    @property
    def name(self) -> str:
        return f"{'overlap' if self.overlap else 'blocking'}_d{self.steps}"


# act(t, prefix) -> the (k, A) actions planned at model step t from the current frame, after `prefix`.
ChunkFn = Callable[[int, np.ndarray | None], np.ndarray]


def play_chunks(act: ChunkFn, step: Callable[[np.ndarray], bool], latency: PlanLatency, hold: np.ndarray,
                max_steps: int) -> int:
    """Run a robot loop under `latency`: `step(action)` executes one model step and says whether the episode
    is over (the goal reached); returns the model steps executed (at most `max_steps`)."""
    queue: deque[np.ndarray] = deque()
    t, launched, d = 0, -latency.steps, latency.steps
    while t < max_steps:
        if not queue:  # nothing to execute: wait for a plan from this frame, holding still meanwhile
            queue.extend([hold] * d + list(act(t, None)))
            launched = t
        elif latency.overlap and len(queue) <= d and t - launched >= d:  # one plan in flight at a time
            prefix = np.stack([*queue, *[hold] * (d - len(queue))])
            queue = deque([*prefix, *act(t, prefix)])
            launched = t
        t += 1
        if step(queue.popleft()):
            break
    return t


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
    """What both controllers share: the goal, the queue of planned actions, the warm start, and the overlap's
    bookkeeping (when to ask for the next chunk, and with which prefix)."""

    def __init__(self, client: CapeClient | AsyncCapeClient, goal: ImageLike, replan_every: int,
                 horizon: int | None, pad: Pad, warm_start: bool, options: dict[str, Any],
                 overlap: bool = False, overlap_steps: int | None = None) -> None:
        if overlap_steps is not None and overlap_steps < 1:
            raise ValueError(f"overlap_steps={overlap_steps} must be >= 1 control steps (None: measured)")
        self.overlap, self.overlap_steps = overlap, overlap_steps
        self.space_limit: int | None = None  # the cost space's horizon (/v1/info), fetched once for a prefix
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
        """Encode the goal once: the same bytes every step also hit the server's goal cache (resized to the
        model's frame size by the client at the first plan, once)."""
        self.goal = image_bytes(goal, self.client.encoder.fmt, quality=self.client.encoder.quality, field="goal")
        self._goal_sized = False

    def _goal_for(self) -> bytes:
        """The goal as the client sends it: resized once to the frame size the client has learnt by now."""
        if not self._goal_sized and self.client.encoder.size is not None:
            self.goal, self._goal_sized = self.client.encoder.bytes(self.goal, "goal"), True
        return self.goal

    def reset(self, goal: ImageLike | None = None) -> None:
        """Forget the queue and the previous plan (a new episode); optionally a new goal."""
        if goal is not None:
            self.set_goal(goal)
        self.queue: deque[np.ndarray] = deque()
        self.last: PlanResult | None = None  # the latest plan, with its timings
        self.executed = 0  # actions of `last` handed out so far
        self.plans = 0
        self.replanned = False  # whether the latest act() asked the server
        self._tick: float | None = None  # when act() was last called, and the control period measured
        self.period_s: float | None = None

    def warm_start(self, ahead: int = 0, horizon: int | None = None) -> np.ndarray | None:
        """The next request's warm start: the previous plan shifted by the executed steps (and the `ahead`
        queued ones a prefix will execute first), cut or padded to `horizon` (default: the controller's)."""
        if self.last is None or not self.use_warm_start:
            return None
        return shift_plan(self.last.plan, self.executed + ahead, horizon or self.horizon, self.pad)

    def _request(self, prefix: np.ndarray | None = None, limit: int | None = None) -> dict[str, Any]:
        """The plan knobs; with a prefix, its actions are not planned again, and H + P stays within `limit`."""
        ahead, horizon, steps = 0 if prefix is None else len(prefix), self.horizon, self.replan_every
        if prefix is not None and limit is not None:
            horizon, steps = after_prefix(horizon or limit, steps, limit - ahead)
        return {"horizon": horizon, "steps": steps, "warm_start": self.warm_start(ahead, horizon), "prefix": prefix,
                **self.options}

    def _clock(self) -> None:
        """Measure the control period: the time between act() calls (a moving average)."""
        now = time.monotonic()
        if self._tick is not None:
            gap = now - self._tick
            self.period_s = gap if self.period_s is None else 0.8 * self.period_s + 0.2 * gap
        self._tick = now

    def _launch_now(self, in_flight: bool) -> bool:
        """Overlap: ask for the next chunk now, while the queue covers the plan's expected latency."""
        return self.overlap and not in_flight and bool(self.queue) and len(self.queue) <= self._lookahead()

    def _lookahead(self) -> int:
        if self.overlap_steps is not None:
            return self.overlap_steps
        if self.last is None or not self.period_s:
            return 1
        return max(1, math.ceil(self.last.latency_ms / 1000 / self.period_s))

    def _space_limit(self, info: Any) -> int | None:
        space = self.options.get("space") or info.default_space
        return (info.space_horizons or {}).get(space, info.horizon)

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
                 pad: Pad = "zero", warm_start: bool = True, overlap: bool = False, overlap_steps: int | None = None,
                 **plan_options: Any) -> None:
        super().__init__(client, goal, replan_every, horizon, pad, warm_start, plan_options, overlap, overlap_steps)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="cape-mpc") if overlap else None
        self._next: Future[PlanResult] | None = None

    def act(self, frame: ImageLike) -> np.ndarray:
        self._clock()
        self.replanned = False
        if self._launch_now(self._next is not None):
            self._next = self._submit(frame, np.stack(self.queue))
        if not self.queue:
            self.replanned = True
            if self._next is not None:  # the chunk asked for during the last one: ready, or waited for
                next_, self._next = self._next, None
                self._accept(next_.result())
            else:
                self.replan(frame)
        return self._pop()

    def replan(self, frame: ImageLike) -> PlanResult:
        """Plan now from `frame` (also usable to force a replan, e.g. after a disturbance)."""
        result = self.client.plan(frame, self._goal_for(), **self._request())
        self._accept(result)
        return result

    def reset(self, goal: ImageLike | None = None) -> None:
        super().reset(goal)
        pending, self._next = getattr(self, "_next", None), None
        if pending is not None:
            pending.cancel()

    def close(self) -> None:
        """Stop the background planner (overlap); the controller still plans, blocking."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool, self.overlap = None, False

    def _submit(self, frame: ImageLike, prefix: np.ndarray) -> Future[PlanResult]:
        assert self._pool is not None
        if self.space_limit is None:
            self.space_limit = self._space_limit(self.client.info())
        return self._pool.submit(self.client.plan, frame, self._goal_for(), **self._request(prefix, self.space_limit))


class AsyncMPCController(_MPCState):
    """`MPCController` over an `AsyncCapeClient`: `await controller.act(frame)`."""

    client: AsyncCapeClient

    def __init__(self, client: AsyncCapeClient, goal: ImageLike, replan_every: int = 1,
                 horizon: int | None = None, *, pad: Pad = "zero", warm_start: bool = True, overlap: bool = False,
                 overlap_steps: int | None = None, **plan_options: Any) -> None:
        super().__init__(client, goal, replan_every, horizon, pad, warm_start, plan_options, overlap, overlap_steps)
        self._next: asyncio.Task[PlanResult] | None = None

    async def act(self, frame: ImageLike) -> np.ndarray:
        self._clock()
        self.replanned = False
        if self._launch_now(self._next is not None):
            if self.space_limit is None:
                self.space_limit = self._space_limit(await self.client.info())
            request = self._request(np.stack(self.queue), self.space_limit)
            self._next = asyncio.ensure_future(self.client.plan(frame, self._goal_for(), **request))
        if not self.queue:
            self.replanned = True
            if self._next is not None:
                next_, self._next = self._next, None
                self._accept(await next_)
            else:
                await self.replan(frame)
        return self._pop()

    def reset(self, goal: ImageLike | None = None) -> None:
        super().reset(goal)
        pending, self._next = getattr(self, "_next", None), None
        if pending is not None:
            pending.cancel()

    async def replan(self, frame: ImageLike) -> PlanResult:
        result = await self.client.plan(frame, self._goal_for(), **self._request())
        self._accept(result)
        return result
