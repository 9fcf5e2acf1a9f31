"""Environments are plug-ins: a toy environment defined only here, with its own dynamics frame and derived
state features, goes through `cape data`, `cape train`, `cape fit-dynamics` and `cape eval mpc` with no change
to the package, and the registry finds the built-in ones (each a package under cape/envs) by itself."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import cape.dynamics
import cape.envs
import cape.state
from cape import load_checkpoint
from cape.cli import main
from cape.data import open_dataset
from cape.dynamics import Residual, register_frame
from cape.envs import Baseline, DoNothing, Env, EnvSpec, Policy, Trajectory, env_names, get_env, register_env
from cape.errors import CapeInputError
from cape.state import Derived, register_derived

BOX, RADIUS, MOVE = 100.0, 8.0, 15.0  # a 100 x 100 box; success within 8 units; moves of at most 15 per step
POINT = EnvSpec(title="Point", generator="tests.point", state_names=("x", "y"), action_names=("dx", "dy"),
                action_units="units of the 100x100 box (relative move)", action_relative=True,
                action_low=(-MOVE, -MOVE), action_high=(MOVE, MOVE), sim_hz=10.0, hold_steps=1,
                error_names=("pos",), headline_error="pos")


class PointState:
    def __init__(self, vector: np.ndarray) -> None:
        self.vector = np.asarray(vector, dtype=np.float64)


class PointMass:
    """A point in a box, moved by relative actions and drawn as a dot on a blank image."""

    name, spec = "point", POINT

    def __init__(self, image_size: int = 16, hold_steps: int | None = None) -> None:
        self.image_size, self.hold_steps = image_size, hold_steps or POINT.hold_steps
        self.pos = np.full(2, BOX / 2)

    def reset(self, rng: np.random.Generator) -> PointState:
        return self.set_state(PointState(rng.uniform(10, BOX - 10, 2)))

    def set_state(self, state: PointState) -> PointState:
        self.pos = state.vector.copy()
        return self.state()

    def state(self) -> PointState:
        return PointState(self.pos)

    def state_from(self, vector: np.ndarray) -> PointState:
        return PointState(vector)

    def step(self, action: np.ndarray) -> PointState:
        self.pos = np.clip(self.pos + np.clip(action, -MOVE, MOVE), 0, BOX)
        return self.state()

    advance = step

    def render(self) -> np.ndarray:
        img = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        x, y = np.clip((self.pos / BOX * self.image_size).astype(int), 1, self.image_size - 2)
        img[y - 1:y + 2, x - 1:x + 2] = (255, 220, 40)
        return img

    def reached(self, state: PointState, goal: PointState) -> bool:
        return self.goal_errors(state, goal)["pos"] < RADIUS

    def goal_errors(self, state: PointState, goal: PointState) -> dict[str, float]:
        return {"pos": float(np.linalg.norm(state.vector - goal.vector))}

    def goal_distance(self, state: PointState, goal: PointState) -> float:
        return self.goal_errors(state, goal)["pos"] / RADIUS

    def objects_moved(self, start: PointState, goal: PointState) -> bool:
        return not self.reached(start, goal)

    def moving_steps(self, states: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.diff(states, axis=0), axis=1) > 1.0

    def scripted_episode(self, seed: np.random.SeedSequence | int, steps: int) -> Trajectory:
        rng = np.random.default_rng(seed)
        state = self.reset(rng)
        frames, states, actions = [self.render()], [state.vector], []
        for _ in range(steps):
            actions.append(rng.uniform(-MOVE, MOVE, 2).astype(np.float32))
            states.append(self.step(actions[-1]).vector)
            frames.append(self.render())
        return Trajectory(np.stack(frames), np.stack(actions), np.asarray(states, np.float32))

    def straight_line(self, start: PointState, goal: PointState, steps: int) -> np.ndarray:
        pos, moves = start.vector.copy(), []
        for _ in range(steps):
            moves.append(np.clip(goal.vector - pos, -MOVE, MOVE))
            pos = pos + moves[-1]
        return np.asarray(moves, np.float32)

    def baselines(self) -> dict[str, Policy]:
        return {"do_nothing": DoNothing(self), "straight_to_goal": StraightToGoal(self)}


class StraightToGoal(Baseline):
    def scripted(self, frame: np.ndarray, t: int) -> np.ndarray:
        return self.env.straight_line(self.env.state(), self.ep.goal, 1)


class PointFrame(Residual):
    """The toy's own dynamics frame: the residual one under its own name, the default of its data."""


def distance_to_centre(state: np.ndarray) -> np.ndarray:
    """(N, 2) positions -> (N, 1): a derived state feature of the toy's data."""
    return np.linalg.norm(state - BOX / 2, axis=1, keepdims=True)


@pytest.fixture
def point() -> Iterator[str]:
    register_env("point", PointMass, "generate point-mass trajectories (a test's toy)")
    register_frame("point", PointFrame, generator=POINT.generator)
    register_derived(POINT.generator, Derived(POINT.state_names, ("centre_distance",), distance_to_centre))
    yield "point"
    # other tests see only the package's environments
    cape.envs._REGISTRY.pop("point")
    cape.dynamics._FRAMES.pop("point"), cape.dynamics._GENERATOR_FRAMES.pop(POINT.generator)
    cape.state._DERIVED.pop(POINT.generator)


def test_builtin_environments_are_found_and_implement_the_protocol() -> None:
    assert "pusht" in env_names()
    with pytest.raises(CapeInputError, match=r"unknown environment 'nope'.*register_env"):
        get_env("nope")
    assert isinstance(PointMass(), Env)


def test_a_name_is_registered_once(point: str) -> None:
    register_env(point, PointMass)  # the same factory again: harmless (a module imported twice)
    with pytest.raises(ValueError, match="already registered"):
        register_env(point, type("OtherPointMass", (PointMass,), {}))
    with pytest.raises(ValueError, match="lower-case identifier"):
        register_env("Point Mass", PointMass)


def test_data_train_and_eval_mpc_on_a_toy_environment(point: str, tmp_path: Path) -> None:
    data, run, report = tmp_path / "point.safetensors", tmp_path / "run", tmp_path / "mpc.json"
    assert main(["data", point, "--episodes", "12", "--steps", "8", "--image-size", "16", "--workers", "1",
                 "--out", str(data)]) == 0
    ds = open_dataset(data)
    assert ds.num_episodes == 12 and ds.frame_shape == (16, 16, 3) and ds.meta.action_names == ("dx", "dy")
    assert ds.meta.action_relative and ds.meta.action_high == (MOVE, MOVE) and ds.meta.frame_stride == 1
    assert ds.meta.info["generator"] == "tests.point" and ds.meta.info["state_names"] == ["x", "y"]
    assert ds.meta.info["block_moving_share"] > 0.5  # nearly every random move is longer than 1 unit

    assert main(["train", "--preset", "tiny", "--data", str(data), "--out", str(run), "--steps", "3",
                 "--n-group", "2", "--group-size", "4", "--warmup", "1", "--val-every", "1000", "--ckpt-every",
                 "1000", "--no-pretrained", "--threads", "1", "--state-weight", "1"]) == 0
    trained = load_checkpoint(run / "model.safetensors")
    assert trained.config.state_features == ("x", "y", "centre_distance")
    assert trained.action_contract is not None and trained.action_contract.env == point  # it names its environment
    fitted = tmp_path / "fitted.safetensors"  # a point's state is its own move: fitted all the same
    assert main(["fit-dynamics", "--checkpoint", str(run / "model.safetensors"), "--data", str(data), "--out",
                 str(fitted), "--steps", "5", "--batch", "8", "--horizon", "2", "--val-every", "5", "--threads", "1",
                 "--allow-robot-state"]) == 0
    assert load_checkpoint(fitted).config.dynamics_frame == "point"

    assert main(["eval", "mpc", "--env", point, "--checkpoint", str(fitted), "--episodes", "2",
                 "--horizon", "4", "--samples", "16", "--elites", "4", "--iterations", "2", "--threads", "1",
                 "--oracle", "--oracle-samples", "16", "--oracle-iterations", "3", "--json", str(report)]) == 0
    out = json.loads(report.read_text())
    assert out["episodes"] == 2 and set(out["baselines"]) == {"do_nothing", "straight_to_goal", "replay", "oracle"}
    assert out["baselines"]["replay"] == 100.0  # the recorded actions reach every goal: the protocol holds
    assert out["baselines"]["straight_to_goal"] == 100.0  # nothing is in the way of a point
    assert set(out["mcnemar_p"]) == {"straight_to_goal"} and out["protocol"]["stride"] == 1
    assert out["options"]["space"] == "dynamics"  # planned with the toy's own frame
    assert set(out["per_episode"][0]["cape"]) == {"success", "steps", "plans", "plan_ms", "pos"}

    inverse = tmp_path / "inverse.safetensors"  # frames and actions alone: the same chain without a state column
    assert main(["fit-inverse", "--checkpoint", str(fitted), "--data", str(data), "--out", str(inverse), "--steps",
                 "5", "--batch", "8", "--hidden", "16", "--layers", "1", "--val-every", "5", "--val-pairs", "16",
                 "--threads", "1"]) == 0
    assert main(["eval", "mpc", "--env", point, "--checkpoint", str(inverse), "--episodes", "2", "--planner",
                 "inverse", "--threads", "1", "--json", str(report)]) == 0
    out = json.loads(report.read_text())
    assert out["options"]["planner"] == "inverse" and out["options"]["execute"] == 1  # the planner's own m
    assert all(e["cape"]["plans"] == e["cape"]["steps"] for e in out["per_episode"])  # one proposal per step
