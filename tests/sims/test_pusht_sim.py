"""PushTSim: exact state placement (angle before position), relative moves, DINO-WM's success test."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("gym_pusht")

from cape_sims.pusht import PushTSim, PushTState, angle_diff, reached

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def sim() -> PushTSim:
    return PushTSim(image_size=32, stride=5)


@pytest.mark.parametrize("angle", [0.0, 1.3, -2.9])
def test_set_state_is_exact(sim: PushTSim, angle: float) -> None:
    """gym-pusht's reset_to_state drifts up to ~90 px for rotated blocks (docs/design.md §8); set_state must not."""
    want = np.array([80.0, 420.0, 300.0, 250.0, angle])  # pusher far from the block: nothing collides
    got = sim.set_state(PushTState(want)).vector
    np.testing.assert_allclose(got[:4], want[:4], atol=1e-6)
    assert angle_diff(got[4], angle) < 1e-6


def test_step_is_a_relative_move(sim: PushTSim) -> None:
    sim.set_state(PushTState(np.array([100.0, 100.0, 350.0, 350.0, 0.0])))
    after = sim.step(np.array([40.0, -20.0]))
    moved = after.agent - np.array([100.0, 100.0])
    assert np.linalg.norm(moved - [40.0, -20.0]) < 0.2 * np.linalg.norm([40.0, -20.0])  # PD controller lag
    np.testing.assert_allclose(after.block, [350.0, 350.0], atol=1e-6)  # not touched
    frame = sim.render()
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8


def test_success_test_and_angle_diff() -> None:
    goal = PushTState(np.array([100.0, 100.0, 200.0, 200.0, 0.1]))
    assert reached(PushTState(np.array([105.0, 100.0, 205.0, 200.0, 0.1 + math.pi / 10])), goal)
    assert not reached(PushTState(np.array([115.0, 100.0, 215.0, 200.0, 0.1])), goal)  # |err| = 21.2
    assert not reached(PushTState(np.array([100.0, 100.0, 200.0, 200.0, 0.1 + math.pi / 8])), goal)
    assert angle_diff(3.1, -3.1) == pytest.approx(2 * math.pi - 6.2)
    assert angle_diff(0.5, 0.5 + 4 * math.pi) == pytest.approx(0.0, abs=1e-9)
