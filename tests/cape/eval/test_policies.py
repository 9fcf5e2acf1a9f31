"""The oracle ceiling, the privileged pusher, the plan schedule, and the paired test of `cape eval mpc`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_pusht")

from cape_sims.pusht import PushTState, reached

from cape.cli import main
from cape.envs.pusht import PrivilegedPusher, PushT, block_centre, goal_distance
from cape.eval.episodes import make_episodes
from cape.eval.mpc import evaluate
from cape.eval.policies import MPCOptions, OracleMPC
from cape.eval.stats import mcnemar_p

pytestmark = pytest.mark.integration


def test_advance_is_step_without_the_reward(sim: PushT) -> None:
    other = PushT(image_size=32)
    rng = np.random.default_rng(0)
    other.set_state(sim.reset(rng))
    for action in rng.uniform(-80, 80, (15, 2)):
        assert np.array_equal(sim.step(action).vector, other.advance(action).vector)


def test_oracle_reaches_goals_with_the_true_dynamics(sim: PushT) -> None:
    episodes = make_episodes(sim, seed=7, episodes=4)
    opts = MPCOptions(samples=32, elites=6, iterations=4)
    oracle = OracleMPC(sim, PushT(image_size=32), opts, seed=0)
    result = evaluate(sim, episodes, oracle, "oracle", max_steps=15)
    assert result.rate() >= 75.0 and all(r.plans >= 1 for r in result.results)


def test_goal_distance_is_below_one_only_inside_the_success_test() -> None:
    goal = PushTState(np.array([100.0, 100.0, 200.0, 200.0, 0.0]))
    near = PushTState(np.array([105.0, 100.0, 203.0, 200.0, 0.1]))
    far = PushTState(np.array([100.0, 100.0, 200.0, 200.0, 0.5]))
    assert goal_distance(near, goal) < 1 and reached(near, goal)
    assert goal_distance(far, goal) > 1 and not reached(far, goal)


def test_privileged_pusher_moves_the_block_towards_its_goal(sim: PushT) -> None:
    start = PushTState(np.array([120.0, 150.0, 250.0, 250.0, 0.0]))  # the T's bar on top, its flat face free
    goal = PushTState(np.array([250.0, 250.0, 250.0, 330.0, 0.0]))
    episodes = make_episodes(sim, seed=7, episodes=1)
    ep = type(episodes[0])(start, goal, episodes[0].goal_frame, episodes[0].recorded, True, 0.0)
    pusher = PrivilegedPusher(sim)
    pusher.reset(ep, ep.goal_frame)
    state = sim.set_state(start)
    before = np.linalg.norm(block_centre(state) - block_centre(goal))
    for t in range(12):
        state = sim.step(pusher.act(np.zeros((32, 32, 3), np.uint8), t)[0])
    assert np.linalg.norm(block_centre(state) - block_centre(goal)) < 0.5 * before


def test_longer_goals_and_schedule(sim: PushT) -> None:
    episodes = make_episodes(sim, seed=7, episodes=2, goal_steps=10)
    assert all(e.recorded.shape == (10, 2) for e in episodes)
    opts = MPCOptions(horizon=5, execute=5, goal_steps=10)
    assert [opts.schedule(t)[0] for t in (0, 5, 8, 9, 12)] == [5, 5, 2, 1, 1]
    with pytest.raises(ValueError, match="goal_steps=0"):
        make_episodes(sim, seed=7, episodes=1, goal_steps=0)


def test_mcnemar_exact() -> None:
    assert mcnemar_p([True] * 10, [False] * 10) == pytest.approx(2 * 0.5**10)
    assert mcnemar_p([True, False], [True, False]) == 1.0
    a, b = [True] * 6 + [False] * 4, [True] * 3 + [False] * 3 + [True] * 1 + [False] * 3
    assert mcnemar_p(a, b) == pytest.approx(0.625)  # 3 vs 1 discordant: 2 * (C(4,0) + C(4,1)) / 2^4
    with pytest.raises(ValueError, match="equal lengths"):
        mcnemar_p([True], [True, False])


def test_mpc_command_with_oracle_and_long_goals(tiny_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "m.json"
    assert main(["eval", "mpc", "--checkpoint", str(tiny_checkpoint), "--episodes", "2", "--samples", "8",
                 "--elites", "2", "--iterations", "1", "--goal-steps", "7", "--oracle", "--oracle-episodes", "1",
                 "--oracle-samples", "8", "--oracle-iterations", "1", "--threads", "1", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["protocol"]["goal_steps"] == 7 and data["protocol"]["max_steps"] == 21
    assert data["baseline_episodes"]["oracle"] == 1 and data["baseline_episodes"]["replay"] == 2
    assert data["oracle_options"]["samples"] == 8 and data["oracle_options"]["iterations"] == 1
    assert "oracle" in data["per_episode"][0] and "oracle" not in data["per_episode"][1]
    assert data["baselines"]["replay"] == 100.0
