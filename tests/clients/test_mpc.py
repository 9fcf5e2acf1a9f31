"""MPCController: queues the planned actions, replans every m steps, warm-starts from the shifted plan; and the
closed-loop protocol's rules that `cape eval mpc` and clients/pusht/run.py share (plan schedule, seeds, rate)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cape_client import CapeClient, MPCController, shift_plan
from cape_client.mpc import plan_schedule, plan_seed, success_rate

PLAN = np.arange(8, dtype=np.float32).reshape(4, 2)  # rows [0 1] [2 3] [4 5] [6 7]


@pytest.mark.parametrize(("executed", "horizon", "pad", "expected"), [
    (0, None, "zero", PLAN),
    (1, None, "zero", [[2, 3], [4, 5], [6, 7], [0, 0]]),
    (2, None, "last", [[4, 5], [6, 7], [6, 7], [6, 7]]),
    (3, 2, "zero", [[6, 7], [0, 0]]),  # a shrinking horizon cuts or pads to the new length
    (1, 2, "zero", [[2, 3], [4, 5]]),
    (5, 3, [9, 9], [[9, 9], [9, 9], [9, 9]]),  # everything executed: all padding (here the action mean)
])
def test_shift_plan(executed, horizon, pad, expected) -> None:
    out = shift_plan(PLAN, executed, horizon, pad)
    np.testing.assert_array_equal(out, np.asarray(expected, np.float32))
    assert out.dtype == np.float32


def test_shift_plan_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="pad"):
        shift_plan(PLAN, 1, pad="mean")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pad vector"):
        shift_plan(PLAN, 1, pad=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="executed"):
        shift_plan(PLAN, -1)


def test_controller_arguments(server, frames) -> None:
    with CapeClient(server.url) as c:
        with pytest.raises(ValueError, match="replan_every"):
            MPCController(c, frames[1], replan_every=5, horizon=3)
        with pytest.raises(TypeError, match="steps"):
            MPCController(c, frames[1], steps=2)
        with pytest.raises(ValueError, match="pad"):
            MPCController(c, frames[1], pad="mean")  # type: ignore[arg-type]


@pytest.mark.integration
def test_controller_replans_every_m_steps_with_a_shifted_warm_start(server, frames) -> None:
    with CapeClient(server.url) as client:
        ctl = MPCController(client, frames[3], replan_every=2, horizon=3, samples=24, iterations=2, seed=4)
        first = ctl.act(frames[0])
        assert ctl.replanned and ctl.plans == 1 and first.shape == (2,)
        plan1 = ctl.last
        np.testing.assert_array_equal(first, plan1.actions[0])
        second = ctl.act(frames[1])
        assert not ctl.replanned
        np.testing.assert_array_equal(second, plan1.actions[1])
        warm = ctl.warm_start()
        np.testing.assert_array_equal(warm, shift_plan(plan1.plan, 2, 3))
        third = ctl.act(frames[2])
        assert ctl.replanned and ctl.plans == 2
        # The server is stateless: the same request with that warm start gives the controller's plan.
        again = client.plan(frames[2], frames[3], horizon=3, steps=2, samples=24, iterations=2, seed=4,
                            warm_start=warm)
        np.testing.assert_array_equal(ctl.last.plan, again.plan)
        np.testing.assert_array_equal(third, again.actions[0])
        ctl.reset()
        assert ctl.last is None and ctl.warm_start() is None and not ctl.queue
        ctl.act(frames[0])
        assert ctl.plans == 1


@pytest.mark.integration
def test_controller_without_warm_start_and_default_horizon(server, frames) -> None:
    with CapeClient(server.url) as client:
        ctl = MPCController(client, frames[2], warm_start=False, seed=1)
        for f in frames[:3]:
            assert ctl.act(f).shape == (2,)
        assert ctl.plans == 3 and ctl.warm_start() is None
        assert ctl.last.plan.shape == (client.info().horizon, 2)  # the server's default horizon


@pytest.mark.parametrize(("horizon", "execute", "shrink", "goal_steps", "expected"), [
    (5, 5, True, 5, [(5, 5), (4, 4), (3, 3), (2, 2), (1, 1), (1, 1), (1, 1)]),  # shrinks to the goal, then 1
    (5, 2, True, 5, [(5, 2), (4, 2), (3, 2), (2, 2), (1, 1), (1, 1), (1, 1)]),  # executes at most m
    (3, 1, False, 5, [(3, 1)] * 7),  # a fixed horizon
    (5, 5, True, 10, [(5, 5)] * 6 + [(4, 4)]),  # a farther goal shrinks later
])
def test_plan_schedule(horizon, execute, shrink, goal_steps, expected) -> None:
    assert [plan_schedule(horizon, execute, shrink, goal_steps, t) for t in range(7)] == expected


def test_plan_seed_is_one_per_episode_and_step_and_reproducible() -> None:
    seeds = {plan_seed(7, episode, t) for episode in range(3) for t in range(20)}
    assert len(seeds) == 60 and all(0 <= s < 2**32 for s in seeds)
    assert plan_seed(7, 1, 3) == plan_seed(7, 1, 3) != plan_seed(8, 1, 3)
    assert plan_seed(7, 1, 3) == int(np.random.SeedSequence([7, 1, 3]).generate_state(1)[0])  # documented rule


def test_success_rate_over_a_mask() -> None:
    successes = [True, False, True, True]
    assert success_rate(successes) == 75.0
    assert success_rate(successes, [True, True, False, False]) == 50.0
    assert math.isnan(success_rate(successes, [False] * 4)) and math.isnan(success_rate([]))
    with pytest.raises(ValueError):
        success_rate(successes, [True])  # a mask of another length is a bug, not a subset


class _Recording:
    """A CapeClient wrapper that records every plan request's options and can make each plan slow."""

    def __init__(self, client: CapeClient, delay_s: float = 0.0) -> None:
        self.client, self.delay_s, self.calls = client, delay_s, []
        self.encoder = client.encoder

    def plan(self, frame, goal, **options):
        import time

        self.calls.append(options)
        time.sleep(self.delay_s)
        return self.client.plan(frame, goal, **options)

    def info(self):
        return self.client.info()


@pytest.mark.integration
def test_overlap_asks_for_the_next_chunk_with_the_queue_as_its_prefix(server, frames) -> None:
    with CapeClient(server.url) as client:
        rec = _Recording(client)
        ctl = MPCController(rec, frames[3], replan_every=2, horizon=2, samples=16, iterations=2, seed=4,
                            overlap=True, overlap_steps=1)
        try:
            first = [ctl.act(frames[0])]  # blocking: nothing to overlap yet
            assert rec.calls[0]["prefix"] is None and ctl.replanned
            chunk = ctl.last
            first.append(ctl.act(frames[1]))  # 1 action left <= 1 step ahead: the next chunk is asked for now
            assert not ctl.replanned and len(rec.calls) == 2
            sent = rec.calls[1]
            np.testing.assert_array_equal(sent["prefix"], chunk.actions[1:])  # the one still to execute
            assert sent["horizon"] == 2 and sent["steps"] == 2  # P + H = 3 within the space's horizon
            np.testing.assert_array_equal(sent["warm_start"], shift_plan(chunk.plan, 2, 2))  # past the prefix
            np.testing.assert_array_equal(np.stack(first), chunk.actions)
            after = ctl.act(frames[2])  # the overlapped chunk takes over where the prefix ends
            assert ctl.replanned and ctl.plans == 2
            again = client.plan(frames[1], frames[3], **sent)  # stateless: the same request, the same plan
            np.testing.assert_array_equal(after, again.actions[0])
        finally:
            ctl.close()


@pytest.mark.integration
def test_overlap_keeps_the_robot_moving_while_a_slow_plan_runs(server, frames) -> None:
    import time

    with CapeClient(server.url) as client:
        rec = _Recording(client, delay_s=0.2)
        ctl = MPCController(rec, frames[3], replan_every=2, horizon=2, samples=8, iterations=1, seed=0,
                            overlap=True, overlap_steps=2)
        try:
            ctl.act(frames[0])
            waits = []
            for i in range(8):  # a 0.25 s control period, plans of 0.2 s and more: asked 2 steps ahead
                time.sleep(0.25)
                t0 = time.monotonic()
                ctl.act(frames[i % 3])
                waits.append(time.monotonic() - t0)
            assert max(waits) < 0.15, waits  # the next chunk was ready when the last one ended
            assert ctl.plans >= 4 and all(c["prefix"] is not None for c in rec.calls[1:])
        finally:
            ctl.close()
        blocking = MPCController(rec, frames[3], replan_every=2, horizon=2, samples=8, iterations=1, seed=0)
        t0 = time.monotonic()
        blocking.act(frames[0])
        blocking.act(frames[1])
        t1 = time.monotonic()
        blocking.act(frames[2])  # without overlap the robot waits for every plan
        assert time.monotonic() - t1 >= 0.2 and t1 - t0 >= 0.2
