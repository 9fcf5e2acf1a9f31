"""`cape eval mpc` on gym-pusht: the protocol (replay must succeed everywhere), options, JSON, GIF."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

pytest.importorskip("gym_pusht")

from cape_sims.pusht import SUCCESS_ANGLE, SUCCESS_POS, PushTState

from cape import load_checkpoint
from cape.cli import main
from cape.envs.pusht import PushT, goal_errors, is_block_moving
from cape.eval.episodes import GOAL_STEPS, make_episodes
from cape.eval.mpc import baselines
from cape.eval.policies import LocalPolicy, MPCOptions

pytestmark = pytest.mark.integration


def test_replay_reaches_every_goal_and_goal_frames_match(sim: PushT) -> None:
    episodes = make_episodes(sim, seed=5, episodes=8)
    assert all(e.frame_error == 0.0 for e in episodes)  # rendering the goal state gives the recorded frame
    assert all(e.recorded.shape == (GOAL_STEPS, 2) for e in episodes)
    results = baselines(sim, episodes, max_steps=3 * GOAL_STEPS)
    assert all(r.success for r in results["replay"].results)
    assert all(r.steps <= GOAL_STEPS for r in results["replay"].results)
    for r in results["replay"].results:  # the final errors are those of a reached goal
        errors = r.errors
        assert np.hypot(errors["agent_px"], errors["block_px"]) < SUCCESS_POS and errors["angle_rad"] < SUCCESS_ANGLE
    assert results["do_nothing"].rate() <= results["replay"].rate()


def test_goal_errors() -> None:
    state = PushTState(np.array([100.0, 100.0, 200.0, 200.0, 0.1]))
    goal = PushTState(np.array([103.0, 104.0, 200.0, 188.0, 2 * np.pi - 0.1]))
    expected = {"agent_px": 5.0, "block_px": 12.0, "angle_rad": 0.2}  # the angle error wraps around
    assert goal_errors(state, goal) == pytest.approx(expected)


def test_block_moving() -> None:
    start = PushTState(np.array([100.0, 100.0, 200.0, 200.0, 0.0]))
    assert not is_block_moving(start, PushTState(np.array([300.0, 300.0, 210.0, 200.0, 0.1])))  # pusher only
    assert is_block_moving(start, PushTState(np.array([100.0, 100.0, 230.0, 200.0, 0.0])))  # moved 30 px
    assert is_block_moving(start, PushTState(np.array([100.0, 100.0, 200.0, 200.0, 0.5])))  # turned > pi/9


def test_shrinking_horizon_and_warm_start_shift(tiny_checkpoint: Path) -> None:
    model = load_checkpoint(tiny_checkpoint)
    mpc = LocalPolicy(model, MPCOptions(horizon=5, execute=2, shrink=True), seed=0)
    assert [mpc.config(t).horizon for t in range(8)] == [5, 4, 3, 2, 1, 1, 1, 1]
    assert [mpc.config(t).steps for t in range(6)] == [2, 2, 2, 2, 1, 1]
    assert LocalPolicy(model, MPCOptions(shrink=False), 0).config(7).horizon == 5
    mpc.mean, mpc.executed = torch.arange(10.0).view(5, 2), 2
    warm = mpc._warm_start(4)
    assert warm.shape == (1, 4, 2)
    assert warm[0, :3].flatten().tolist() == [4.0, 5.0, 6.0, 7.0, 8.0, 9.0] and warm[0, 3].tolist() == [0, 0]


def test_end_to_end_json_and_gif(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    out, gif = tmp_path / "m.json", tmp_path / "m.gif"
    argv = ["eval", "mpc", "--env", "pusht", "--checkpoint", str(tiny_checkpoint), "--episodes", "2",
            "--samples", "12", "--iterations", "2", "--elites", "3", "--max-steps", "6", "--execute", "3",
            "--json", str(out), "--gif", str(gif), "--threads", "1"]
    assert main(argv) == 0
    assert "straight to goal" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["episodes"] == 2 and 0.0 <= data["success_rate"] <= 100.0
    assert set(data["block_moving"]) == {"episodes", "success_rate"}
    assert set(data["baselines"]) == {"do_nothing", "straight_to_goal", "privileged_pusher", "replay"}
    assert set(data["final_errors_block_moving"]) == {"cape", *data["baselines"]}
    assert set(data["mcnemar_p"]) == {"straight_to_goal", "privileged_pusher"}
    assert all(0.0 <= p <= 1.0 for v in data["mcnemar_p"].values() for p in v.values())
    assert data["protocol"]["goal_steps"] == 5 and data["protocol"]["max_steps"] == 6
    assert set(data["per_episode"][0]["cape"]) >= {"success", "agent_px", "block_px", "angle_rad"}
    assert data["baselines"]["replay"] == 100.0
    assert data["options"]["execute"] == 3 and data["plan_ms_per_step"] > 0
    assert {"mean_steps", "plan_ms_per_plan", "protocol", "per_episode"} <= set(data)
    ranking = data["cost_ranking"]
    misses = ranking["straight_misses"]  # the share is over the goals the straight line misses; null if none
    assert (ranking["recorded_first"] is None) == (misses == 0) and 0 <= misses <= 2
    assert set(ranking["median_cost"]) == {"recorded", "straight"}
    frames = Image.open(gif)
    assert frames.size == (2 * 2 * 32, 2 * 32) and frames.n_frames >= 2  # current | goal, upscaled 2x


def test_variant_grid_and_cost_space(tiny_checkpoint: Path) -> None:
    from cape.eval.mpc import variant_grid

    base = MPCOptions()
    grid = variant_grid(base)
    assert base.space == "latent" and base not in grid and len(grid) == len(set(grid)) == 8
    assert [v for v in grid if v.space != base.space] == [MPCOptions(space="projected")]  # the paper's cost
    model = load_checkpoint(tiny_checkpoint)
    for space, dim in (("latent", model.config.d_model), ("projected", model.config.proj_dim)):
        mpc = LocalPolicy(model, MPCOptions(space=space), seed=0)
        ep = make_episodes(PushT(image_size=32), 3, 1)[0]
        mpc.reset(ep, ep.goal_frame)
        assert mpc.goal.shape == (1, dim) and mpc.config(0).space == space


def test_moving_only_episodes_are_the_moving_subset_of_the_stream(sim: PushT) -> None:
    from cape.eval.episodes import make_episodes, moving_episodes

    moving = moving_episodes(sim, seed=3, episodes=4)
    plain = [e for e in make_episodes(sim, seed=3, episodes=40) if e.block_moving][:4]
    assert len(moving) == 4 and all(e.block_moving for e in moving)
    for a, b in zip(moving, plain, strict=True):
        np.testing.assert_array_equal(a.start.vector, b.start.vector)
        np.testing.assert_array_equal(a.recorded, b.recorded)


def test_moving_only_cli_reports_only_moving_goals(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.json"
    assert main(["eval", "mpc", "--env", "pusht", "--checkpoint", str(tiny_checkpoint), "--episodes", "2",
                 "--samples", "8", "--iterations", "1", "--elites", "2", "--max-steps", "2", "--moving-only",
                 "--json", str(out), "--threads", "1"]) == 0
    assert "2 block-moving episodes" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["block_moving"]["episodes"] == 2 and data["protocol"]["moving_only"] is True
    assert all(e["block_moving"] for e in data["per_episode"])
