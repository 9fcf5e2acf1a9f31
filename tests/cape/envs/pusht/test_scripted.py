"""The PushT generator against the real gym-pusht simulator (integration: needs gym-pusht, ~15 s)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_pusht")

from cape_sims.pusht import ACTION_NAMES, PushTSim, PushTState

from cape.cli import main
from cape.data import open_dataset
from cape.envs.base import episode_seeds
from cape.envs.pusht import PushT
from cape.envs.pusht.scripted import Trajectory, generate_episode, rollout
from cape.envs.recording import moving_share

pytestmark = pytest.mark.integration

STEPS, STRIDE, SIZE = 40, 5, 64


@pytest.fixture(scope="module")
def sim() -> PushTSim:
    return PushTSim(image_size=SIZE, stride=STRIDE)


@pytest.fixture(scope="module")
def episodes(sim: PushTSim) -> list[Trajectory]:
    return [generate_episode(s, STEPS, STRIDE, SIZE, sim=sim) for s in episode_seeds(0, 6)]


def test_documented_shapes(episodes: list[Trajectory]) -> None:
    for t in episodes:
        assert t.frames.shape == (STEPS + 1, SIZE, SIZE, 3) and t.frames.dtype == np.uint8
        assert t.actions.shape == (STEPS, 2) and t.actions.dtype == np.float32
        assert t.states.shape == (STEPS + 1, 5) and t.states.dtype == np.float32
        assert np.isfinite(t.actions).all() and (np.abs(t.actions) <= 80.0).all()  # relative px moves
        assert ((t.states[:, :4] >= 0) & (t.states[:, :4] <= 512)).all()


def test_block_moves_often(episodes: list[Trajectory]) -> None:
    states = np.concatenate([t.states for t in episodes])
    ends = np.cumsum([len(t.states) for t in episodes])
    assert moving_share(PushT(SIZE, STRIDE), states, ends) > 0.25


def test_same_seed_same_episode(episodes: list[Trajectory]) -> None:
    fresh = generate_episode(episode_seeds(0, 6)[2], STEPS, STRIDE, SIZE)  # a new simulator instance
    np.testing.assert_array_equal(fresh.frames, episodes[2].frames)
    np.testing.assert_array_equal(fresh.actions, episodes[2].actions)
    np.testing.assert_array_equal(fresh.states, episodes[2].states)
    other = generate_episode(episode_seeds(1, 6)[2], STEPS, STRIDE, SIZE)
    assert not np.array_equal(other.actions, episodes[2].actions)


def test_replay_from_recorded_start_reproduces_states(sim: PushTSim, episodes: list[Trajectory]) -> None:
    """set_state (angle first, then position) puts the simulator back exactly where the episode began."""
    for t in episodes:
        replay = rollout(sim, PushTState(t.states[0].astype(np.float64)), t.actions)
        assert np.abs(replay.states[:, :4] - t.states[:, :4]).max() < 0.5
        assert np.abs(replay.states[:, 4] - t.states[:, 4]).max() < 0.01


def test_cli_pusht(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pusht.safetensors"
    assert main(["data", "pusht", "--episodes", "4", "--seed", "1", "--out", str(out), "--workers", "1"]) == 0
    printed = capsys.readouterr().out  # defaults: 40 steps, stride 5, 96 px
    assert "4 episodes, 164 frames" in printed and "block moves in" in printed and "% of steps" in printed
    ds = open_dataset(out)
    assert ds.num_episodes == 4 and ds.frame_shape == (96, 96, 3) and ds.meta.action_names == ACTION_NAMES
    assert ds.episode(0).actions.shape == (40, 2) and ds.state is not None and ds.meta.frame_stride == 5
    assert 0.0 <= ds.meta.info["block_moving_share"] <= 1.0


def test_agent_state_data_holds_no_block_column(tmp_path: Path) -> None:
    """`--state agent`: the pusher's xy alone, as lerobot/pusht records it; frames and actions as `full`'s."""
    full, agent = tmp_path / "full.safetensors", tmp_path / "agent.safetensors"
    for path, view in ((full, "full"), (agent, "agent")):
        assert main(["data", "pusht", "--episodes", "3", "--seed", "1", "--steps", "6", "--image-size", "32",
                     "--out", str(path), "--workers", "1", "--state", view]) == 0
    a, f = open_dataset(agent), open_dataset(full)
    assert a.meta.info["state_names"] == ["agent_x", "agent_y"] and a.meta.info["state_view"] == "agent"
    assert a.state is not None and a.state.shape == (a.num_frames, 2)
    assert not any("block" in n for n in a.meta.info["state_names"])
    np.testing.assert_array_equal(a.state, f.state[:, :2])
    np.testing.assert_array_equal(a.all_frames(), f.all_frames())
    np.testing.assert_array_equal(a.actions, f.actions)


def test_an_unknown_state_view_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        main(["data", "pusht", "--episodes", "1", "--out", str(tmp_path / "x.safetensors"), "--state", "block"])
