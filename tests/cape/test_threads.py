"""The adaptive thread controller: it keeps the faster count, notices a neighbour, and probes rarely."""

from __future__ import annotations

import pytest
import torch

from cape.threads import AUTO, AdaptiveThreads, controller_for, parse_threads, timed, use_threads

WORK = 300 * 5


def drive(controller: AdaptiveThreads, seconds: dict[int, float], iterations: int) -> list[int]:
    """Run `iterations` iterations where a count takes seconds[count]; return the counts chosen."""
    chosen = []
    for _ in range(iterations):
        n = controller.choose(WORK)
        controller.observe(n, seconds[n], WORK)
        chosen.append(n)
    return chosen


QUIET = {1: 0.050, 2: 0.026}  # measured shape: two threads twice as fast on a quiet 2-core machine
BUSY = {1: 0.047, 2: 0.150}  # one core taken by a neighbour: two threads wait for the one without a core


def test_ladder() -> None:
    assert AdaptiveThreads(most=1).ladder() == [1]
    assert AdaptiveThreads(most=2).ladder() == [1, 2]
    assert AdaptiveThreads(most=6).ladder() == [1, 2, 4, 6]


def test_quiet_machine_keeps_all_threads_and_probes_rarely() -> None:
    chosen = drive(AdaptiveThreads(most=2), QUIET, 600)
    assert chosen[:8] == [2] * 8
    assert chosen[-1] == 2
    assert chosen.count(1) <= 8  # probes back off: 8, 16, 32, ... iterations apart


def test_busy_machine_drops_to_one_thread_within_a_plan() -> None:
    controller = AdaptiveThreads(most=2)
    drive(controller, QUIET, 20)  # the best two-thread time is known from a quiet spell
    chosen = drive(controller, BUSY, 300)
    assert chosen[2:].count(2) <= 6  # the slowdown itself triggers the probe; later probes back off
    assert controller.current == 1
    total = sum(BUSY[n] for n in chosen)
    assert total <= 1.1 * 300 * BUSY[1]  # within 10 % of one fixed thread


def test_returns_to_all_threads_when_the_neighbour_leaves() -> None:
    controller = AdaptiveThreads(most=2)
    drive(controller, BUSY, 50)
    assert controller.current == 1
    drive(controller, QUIET, 200)
    assert controller.current == 2


def test_a_new_work_size_is_timed_at_the_current_count_before_any_probe() -> None:
    controller = AdaptiveThreads(most=2)
    drive(controller, QUIET, 8)
    assert controller.choose(WORK + 1) == controller.current


def test_timed_sets_torch_threads_and_records() -> None:
    previous = torch.get_num_threads()
    seen = []
    controller = AdaptiveThreads(most=2)
    try:
        with use_threads(controller):
            costs = timed(lambda cand: (seen.append(torch.get_num_threads()), cand.sum((2, 3)))[1])
        out = costs(torch.zeros(2, 7, 3, 2))
    finally:
        torch.set_num_threads(previous)
    assert out.shape == (2, 7)
    assert seen == [2]
    assert (2 * 7 * 3, 2) in controller._mean


def test_timed_is_identity_without_a_controller() -> None:
    def f(c: torch.Tensor) -> torch.Tensor:
        return c

    assert timed(f) is f


@pytest.mark.parametrize(("value", "expected"), [("auto", AUTO), (None, None), ("3", 3), (2, 2)])
def test_parse_threads(value: object, expected: object) -> None:
    assert parse_threads(value, "CAPE_THREADS") == expected  # type: ignore[arg-type]


@pytest.mark.parametrize("value", ["0", "-1", "many", 0])
def test_parse_threads_refuses(value: object) -> None:
    with pytest.raises(ValueError, match=r"CAPE_THREADS.*'auto' or a thread count >= 1"):
        parse_threads(value, "CAPE_THREADS")  # type: ignore[arg-type]


def test_controller_for() -> None:
    previous = torch.get_num_threads()
    try:
        assert controller_for(1) is None
        assert torch.get_num_threads() == 1
        controller = controller_for(AUTO)
        assert controller is not None
        assert controller.most >= 1
    finally:
        torch.set_num_threads(previous)


def test_refuses_no_cores() -> None:
    with pytest.raises(ValueError, match="most=0"):
        AdaptiveThreads(most=0)
