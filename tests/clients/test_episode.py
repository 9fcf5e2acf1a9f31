"""The one episode loop (`cape_client.episode.play_episode`) on a toy world and a toy policy, torch-free: the
goal reached ends it, the budget caps it, the GIF gets every frame, and a plan latency holds still (blocking)
or plans during the chunk with its rest as the prefix (overlap). `cape eval mpc` and the runners play this one
function (the last tests)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from cape_client import episode, runner
from cape_client.episode import Delay, Outcome, play_episode
from cape_client.mpc import PlanLatency

SIDE = 4  # toy frames (SIDE, SIDE, 3) uint8


@dataclass(frozen=True)
class Line:
    """A toy episode: start on a line and a goal position to reach (or pass)."""

    start: float
    goal: float


class LineWorld:
    """`World[Line]`: a point on a line moved by 1-D actions; its frame's pixels are its position."""

    def __init__(self) -> None:
        self.executed: list[float] = []

    def goal_frame(self, ep: Line) -> np.ndarray:
        return self.frame(ep.goal)

    def start(self, ep: Line) -> tuple[np.ndarray, bool]:
        self.pos, self.goal = ep.start, ep.goal
        return self.frame(self.pos), self.pos >= self.goal

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        assert action.shape == (1,)
        self.executed.append(float(action[0]))
        self.pos += float(action[0])
        return self.frame(self.pos), self.pos >= self.goal

    @staticmethod
    def frame(pos: float) -> np.ndarray:
        return np.full((SIDE, SIDE, 3), int(pos) % 256, np.uint8)


class Steady:
    """`Policy[Line]`: chunks of `k` moves of `speed`, the chunk's moves numbered by the step they were planned at
    (so the test can tell which plan an executed action came from); it records every call."""

    def __init__(self, k: int, speed: float = 1.0) -> None:
        self.k, self.speed = k, speed
        self.resets: list[tuple[Line, np.ndarray]] = []
        self.calls: list[tuple[int, np.ndarray, np.ndarray | None]] = []

    def reset(self, ep: Line, goal: np.ndarray) -> None:
        self.resets.append((ep, goal))

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray:
        self.calls.append((t, frame, prefix))
        return np.full((self.k, 1), self.speed + t / 1000, np.float32)  # (k, A = 1)


def test_the_goal_reached_ends_the_episode() -> None:
    world, policy = LineWorld(), Steady(k=2)
    assert play_episode(world, Line(0, 3), policy, max_steps=10) == Outcome(success=True, steps=3)
    assert len(world.executed) == 3 and [t for t, _, _ in policy.calls] == [0, 2]  # replans when the chunk ends
    (ep, goal), = policy.resets
    assert ep == Line(0, 3) and np.array_equal(goal, LineWorld.frame(3))
    assert all(prefix is None for _, _, prefix in policy.calls)
    assert int(policy.calls[1][1][0, 0, 0]) == 2  # the frame the plan at step 2 saw: the point at 2


def test_the_budget_caps_an_episode_that_never_succeeds() -> None:
    world, policy = LineWorld(), Steady(k=3, speed=-1.0)
    assert play_episode(world, Line(0, 5), policy, max_steps=7) == Outcome(success=False, steps=7)
    assert len(world.executed) == 7 and [t for t, _, _ in policy.calls] == [0, 3, 6]


def test_a_goal_reached_at_the_start_plans_nothing() -> None:
    world, policy, frames = LineWorld(), Steady(k=2), []
    assert play_episode(world, Line(4, 2), policy, max_steps=5, frames=frames) == Outcome(True, 0)
    assert policy.calls == [] and len(policy.resets) == 1 and len(frames) == 1


def test_the_gif_gets_the_start_and_every_step_beside_the_goal() -> None:
    world, frames = LineWorld(), []
    outcome = play_episode(world, Line(0, 4), Steady(k=3), max_steps=10, frames=frames)
    assert outcome.steps == 4 and len(frames) == outcome.steps + 1
    assert all(f.shape == (SIDE, 2 * SIDE, 3) and f.dtype == np.uint8 for f in frames)
    assert [int(f[0, 0, 0]) for f in frames] == [0, 1, 2, 3, 4]  # current | goal, left to right
    assert all(int(f[0, -1, 0]) == 4 for f in frames)


def test_a_blocking_latency_holds_still_for_each_plan() -> None:
    world, policy = LineWorld(), Steady(k=3)
    delay = Delay(PlanLatency(2, overlap=False), action_dim=1)
    outcome = play_episode(world, Line(0, 100), policy, max_steps=10, delay=delay)
    assert outcome == Outcome(False, 10) and [t for t, _, _ in policy.calls] == [0, 5]  # 2 held + 3 per plan
    assert world.executed[:2] == [0.0, 0.0] and world.executed[5:7] == [0.0, 0.0]
    assert all(prefix is None for _, _, prefix in policy.calls)


def test_an_overlapping_latency_plans_during_the_chunk_after_its_rest() -> None:
    world, policy = LineWorld(), Steady(k=3)
    delay = Delay(PlanLatency(2, overlap=True), action_dim=1)
    play_episode(world, Line(0, 100), policy, max_steps=11, delay=delay)
    (t0, _, p0), (t1, _, p1), (t2, _, p2), *_ = policy.calls
    assert (t0, p0, t1, t2) == (0, None, 3, 6)  # the first plan blocks; then one plan every 3 steps
    first = np.float32(1.0)
    np.testing.assert_array_equal(p1, np.full((2, 1), first))  # the chunk's last 2 moves, not planned again
    assert world.executed[:2] == [0.0, 0.0] and len(world.executed) == 11  # held only for the first plan
    assert world.executed[2:5] == pytest.approx([1.0] * 3) and world.executed[5:8] == pytest.approx([1.003] * 3)
    assert p2 is not None and len(p2) == 2


def test_cape_eval_mpc_and_the_runners_play_the_one_loop_and_policy_protocol() -> None:
    """The runner's episodes go through `play_episode` itself (cape's side: tests/cape/eval/test_world.py)."""
    assert runner.play_episode is episode.play_episode
    assert not hasattr(runner, "Policy") and not hasattr(runner, "RemoteMPC")  # no second protocol, no old name
    assert runner.Delay is episode.Delay
