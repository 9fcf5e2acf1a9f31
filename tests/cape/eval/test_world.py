"""`cape eval mpc` plays its episodes through the one episode loop (`cape_client.episode.play_episode`, the
runners' too) on an `Env` as its `World` (`EnvWorld`), with the one `Policy` protocol; baselines, which read the
true state, play through it as CAPE does."""

from __future__ import annotations

import cape_client.episode
import numpy as np
import pytest
from cape_client import runner

pytest.importorskip("gym_pusht")

import cape.envs
import cape.eval.mpc
from cape.envs.pusht import PushT, StraightToGoal
from cape.eval.episodes import make_episodes
from cape.eval.mpc import run_episode
from cape.eval.policies import Replay
from cape.eval.world import EnvWorld

pytestmark = pytest.mark.integration


def test_cape_eval_mpc_and_the_runners_call_the_same_loop_with_the_same_protocol() -> None:
    assert cape.eval.mpc.play_episode is cape_client.episode.play_episode is runner.play_episode
    assert cape.envs.Policy is cape.envs.base.Policy is cape_client.episode.Policy


def test_the_env_world_lands_on_the_start_renders_and_tests_the_goal(sim: PushT) -> None:
    ep = make_episodes(sim, 0, 1)[0]
    world = EnvWorld(sim)
    np.testing.assert_array_equal(world.goal_frame(ep), ep.goal_frame)
    frame, done = world.start(ep)
    assert not done and np.array_equal(world.state.vector, ep.start.vector)
    np.testing.assert_array_equal(frame, sim.render())
    for action in ep.recorded:  # the recorded actions lead to the goal
        frame, done = world.step(action)
    assert done and np.array_equal(frame, sim.render()) and world.state is not None


def test_a_baseline_plays_through_the_loop_with_its_gif_and_final_errors(sim: PushT) -> None:
    ep = make_episodes(sim, 0, 2)[1]
    frames: list[np.ndarray] = []
    result = run_episode(sim, ep, Replay(sim), max_steps=15, frames=frames)
    assert result.success and result.steps <= len(ep.recorded) and (result.plans, result.plan_ms) == (0, 0.0)
    assert len(frames) == result.steps + 1 and frames[0].shape == (32, 64, 3)
    assert result.errors == sim.goal_errors(sim.state(), ep.goal)
    straight = run_episode(sim, ep, StraightToGoal(sim), max_steps=3)
    assert straight.steps <= 3 and set(straight.errors) == set(sim.spec.error_names)


def test_a_baseline_refuses_a_prefix(sim: PushT) -> None:
    policy = StraightToGoal(sim)
    ep = make_episodes(sim, 0, 1)[0]
    policy.reset(ep, ep.goal_frame)
    sim.set_state(ep.start)
    assert policy.act(ep.goal_frame, 0).shape == (1, 2)
    with pytest.raises(NotImplementedError, match="no prefix"):
        policy.act(ep.goal_frame, 0, np.zeros((2, 2), np.float32))
