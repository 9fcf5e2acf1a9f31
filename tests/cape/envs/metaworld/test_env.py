"""Meta-World reach-v3 / push-v3 on the real simulator (MuJoCo, headless EGL): exact resets to recorded
states, frames, the success tests, the shipped expert, `cape data` and `cape eval mpc` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import cape_sims.metaworld  # noqa: F401  first: it picks headless EGL before mujoco is imported
import numpy as np
import pytest

pytest.importorskip("metaworld")

from cape_sims.metaworld import STATE_NAMES

from cape.cli import main
from cape.data import open_dataset
from cape.envs import Env, get_env
from cape.envs.metaworld import SUCCESS_HAND, MetaWorldPush, MetaWorldReach

pytestmark = pytest.mark.integration
SIZE = 32  # small frames: these check the simulator, not the picture


@pytest.fixture(scope="module")
def push() -> MetaWorldPush:
    return MetaWorldPush(SIZE)


@pytest.fixture(scope="module")
def reach() -> MetaWorldReach:
    return MetaWorldReach(SIZE)


def test_registered_and_implementing_the_protocol(push: MetaWorldPush) -> None:
    assert get_env("metaworld-push") is MetaWorldPush and get_env("metaworld-reach") is MetaWorldReach
    assert isinstance(push, Env) and push.spec.state_names == STATE_NAMES
    contract = push.spec.contract()
    assert contract.hold_steps == 5 and contract.fps == 16.0 and contract.low == (-1.0,) * 4


def test_a_reset_to_a_recorded_state_replays_frames_and_states_exactly(push: MetaWorldPush) -> None:
    rng = np.random.default_rng(3)
    start = push.reset(rng)
    actions = rng.uniform(-1, 1, (6, 4))
    first = [(push.step(a).physics, push.render()) for a in actions]
    assert push.set_state(start).vector.tolist() == start.vector.tolist()
    again = [(push.step(a).physics, push.render()) for a in actions]
    for (p1, f1), (p2, f2) in zip(first, again, strict=True):
        assert np.array_equal(p1, p2) and np.array_equal(f1, f2)
    assert not np.array_equal(first[0][1], first[-1][1])  # the arm moved on screen


def test_frames_and_state_vector(reach: MetaWorldReach) -> None:
    state = reach.reset(np.random.default_rng(0))
    frame = reach.render()
    assert frame.shape == (SIZE, SIZE, 3) and frame.dtype == np.uint8 and frame.std() > 5
    assert state.vector.shape == (7,) and 0.0 <= state.gripper <= 1.0 and 0.0 < state.object[2] < 0.05


def test_success_against_a_goal_equal_to_the_start_and_a_far_one(reach: MetaWorldReach, push: MetaWorldPush) -> None:
    for env in (reach, push):
        start = env.reset(np.random.default_rng(1))
        assert env.reached(start, start) and env.goal_distance(start, start) == 0.0
        assert not env.objects_moved(start, start)
    far = reach.state_from(start.vector + np.r_[0, 0, 2 * SUCCESS_HAND, 0, 0, 0, 0])
    assert not reach.reached(start, far) and push.reached(start, far)  # push only asks for the puck
    assert reach.goal_distance(start, far) == pytest.approx(2.0) and push.goal_distance(start, far) < 1.0
    pushed = push.state_from(start.vector + np.r_[0, 0, 0, 0, 2 * SUCCESS_HAND, 0, 0])
    assert not push.reached(start, pushed) and push.objects_moved(start, pushed)
    assert push.goal_distance(start, pushed) > 2.0  # the puck's 2 plus the hand's distance to it (shaping)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_shipped_expert_solves_the_task_in_40_model_steps(push: MetaWorldPush, reach: MetaWorldReach,
                                                                 seed: int) -> None:
    for env in (reach, push):
        env.reset(np.random.default_rng(seed))
        for _ in range(40):
            state = env.step(env.expert_action())
            point = env.env.tcp_center if env is reach else state.object
            if np.linalg.norm(point - env.env._target_pos) < 0.05:  # Meta-World's own success test
                break
        else:
            pytest.fail(f"{env.name}: the expert did not reach Meta-World's goal (seed {seed})")


def test_straight_line_reaches_a_reachable_hand_goal(reach: MetaWorldReach) -> None:
    start = reach.reset(np.random.default_rng(2))
    goal = reach.state_from(start.vector + np.r_[0.08, 0.05, -0.04, 0, 0, 0, 0])
    for action in reach.straight_line(start, goal, 4):
        state = reach.step(action)
    assert reach.reached(state, goal)


def test_cape_data_writes_a_native_dataset_with_the_state_and_contract(tmp_path: Path) -> None:
    out = tmp_path / "push.safetensors"
    assert main(["data", "metaworld", "--task", "push-v3", "--episodes", "2", "--steps", "6", "--image-size", "16",
                 "--workers", "1", "--out", str(out)]) == 0
    ds = open_dataset(out)
    assert ds.num_episodes == 2 and ds.frame_shape == (16, 16, 3) and ds.state.shape == (14, 7)
    assert ds.meta.action_names == ("dx", "dy", "dz", "gripper") and ds.meta.frame_stride == 5
    assert ds.meta.action_relative and ds.meta.action_high == (1.0,) * 4 and ds.meta.fps == 16.0
    assert ds.meta.info["generator"] == "cape.data.metaworld.push-v3"
    assert ds.meta.info["state_names"] == list(STATE_NAMES)


def test_eval_mpc_runs_on_the_arm(tmp_path: Path) -> None:
    data, run, report = tmp_path / "reach.safetensors", tmp_path / "run", tmp_path / "mpc.json"
    assert main(["data", "metaworld-reach", "--episodes", "4", "--steps", "6", "--image-size", "16",
                 "--workers", "1", "--out", str(data)]) == 0
    assert main(["train", "--preset", "tiny", "--data", str(data), "--out", str(run), "--steps", "2",
                 "--n-group", "2", "--group-size", "4", "--warmup", "1", "--val-every", "1000", "--ckpt-every",
                 "1000", "--no-pretrained", "--threads", "1"]) == 0
    assert main(["eval", "mpc", "--env", "metaworld-reach", "--checkpoint", str(run / "model.safetensors"),
                 "--episodes", "2", "--goal-steps", "3", "--horizon", "3", "--samples", "8", "--elites", "2",
                 "--iterations", "1", "--threads", "1", "--oracle", "--oracle-samples", "8",
                 "--oracle-iterations", "2", "--json", str(report)]) == 0
    out = json.loads(report.read_text())
    assert set(out["baselines"]) == {"do_nothing", "straight_to_goal", "replay", "oracle"}
    assert out["baselines"]["replay"] == 100.0  # the recorded actions from the exact start reach every goal
    assert out["protocol"]["max_goal_frame_error"] == 0.0 and out["protocol"]["stride"] == 5
    assert set(out["per_episode"][0]["cape"]) >= {"success", "hand_cm", "object_cm"}
