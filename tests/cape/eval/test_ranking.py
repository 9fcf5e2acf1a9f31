"""The cost-ranking check of `cape eval mpc`: the straight line, the shares, and the costs themselves."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")

from cape_sims.pusht import PushTState

from cape import load_checkpoint
from cape.envs.pusht import PushT, straight_line
from cape.envs.pusht.scripted import MAX_MOVE
from cape.eval.episodes import make_episodes
from cape.eval.ranking import CostRanking, rank_costs
from cape.plan.cem import CEMConfig, candidate_costs, goal_tokens


def test_straight_line_reaches_the_goal_pusher_in_clipped_moves() -> None:
    start = PushTState(np.array([100.0, 100.0, 0.0, 0.0, 0.0]))
    goal = PushTState(np.array([300.0, 50.0, 0.0, 0.0, 0.0]))
    moves = straight_line(start, goal, 5)
    expected = [[MAX_MOVE, -50.0], [MAX_MOVE, 0.0], [200.0 - 2 * MAX_MOVE, 0.0], [0.0, 0.0], [0.0, 0.0]]
    np.testing.assert_allclose(moves, expected)
    assert moves.dtype == np.float32


def test_recorded_first_counts_only_the_goals_the_straight_line_misses() -> None:
    ranking = CostRanking(recorded=[0.1, 0.5, 0.2, 0.9, 0.1], straight=[0.2, 0.4, 0.3, 0.1, 0.9],
                          straight_reaches=[False, False, False, False, True])
    assert ranking.recorded_first() == 50.0  # the fifth episode is left out: the straight line reaches it
    assert ranking.recorded_first([True, True, False, False, True]) == 50.0
    assert ranking.recorded_first([True, False, True, False, False]) == 100.0
    assert math.isnan(ranking.recorded_first([False, False, False, False, True]))
    assert ranking.misses([True, True, False, False, True]) == 2
    assert ranking.medians() == {"recorded": pytest.approx(0.2), "straight": pytest.approx(0.3)}
    summary = ranking.summary([True, False, True, False, True])
    assert summary["straight_misses"] == 4 and summary["straight_misses_block_moving"] == 2


def _planner_cost(model, sim, ep, moves: np.ndarray, cost: str) -> float:
    sim.set_state(ep.start)
    with torch.no_grad():
        ctx = model.context(torch.from_numpy(sim.render()[None]))
        goal = goal_tokens(model, model.context(torch.from_numpy(ep.goal_frame[None])), "latent")
        cand = model.normalize_actions(torch.from_numpy(moves.astype(np.float32)))[None, None]
        return float(candidate_costs(model, ctx, goal, cand, CEMConfig(horizon=5, space="latent", cost=cost))[0, 0])


@pytest.mark.integration
@pytest.mark.parametrize("cost", ["final", "all"])
def test_rank_costs_are_the_planners_costs(tiny_checkpoint: Path, cost: str) -> None:
    model = load_checkpoint(tiny_checkpoint)
    sim = PushT(image_size=32)
    episodes = make_episodes(sim, seed=4, episodes=3)
    ranking = rank_costs(model, sim, episodes, "latent", cost)
    assert len(ranking.recorded) == len(ranking.straight) == len(ranking.straight_reaches) == 3
    for i, ep in enumerate(episodes):  # recompute both costs the way CEM would
        line = straight_line(ep.start, ep.goal, 5)
        assert ranking.recorded[i] == pytest.approx(_planner_cost(model, sim, ep, ep.recorded, cost), abs=1e-5)
        assert ranking.straight[i] == pytest.approx(_planner_cost(model, sim, ep, line, cost), abs=1e-5)


@pytest.mark.integration
def test_straight_reaches_is_the_simulators_verdict(tiny_checkpoint: Path) -> None:
    from cape_sims.pusht import reached

    model = load_checkpoint(tiny_checkpoint)
    sim = PushT(image_size=32)
    episodes = make_episodes(sim, seed=4, episodes=6)
    ranking = rank_costs(model, sim, episodes, "latent")
    for ep, hit in zip(episodes, ranking.straight_reaches, strict=True):
        moves = straight_line(ep.start, ep.goal, 5)
        states = [sim.set_state(ep.start)] + [sim.step(m.astype(np.float64)) for m in moves]
        assert hit == any(reached(s, ep.goal) for s in states)


@pytest.mark.integration
def test_a_model_shorter_than_the_goal_is_not_ranked() -> None:
    from cape import CapeConfig, CapeModel

    model = CapeModel(CapeConfig.preset("tiny")).eval()  # horizon 4 < the goal's 5 steps
    sim = PushT(image_size=16)
    ranking = rank_costs(model, sim, make_episodes(sim, seed=4, episodes=2), "latent")
    assert ranking.recorded == [] and math.isnan(ranking.recorded_first([True, False]))
    assert ranking.summary([True, False])["straight_misses"] == 0
    assert "not measured" in ranking.describe([True, False])
    assert math.isnan(ranking.summary([True, False])["recorded_first_block_moving"])


@pytest.mark.integration
def test_eval_ranking_command_matches_the_mpc_episodes(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    from cape.cli import main

    out = tmp_path / "r.json"
    argv = ["eval", "ranking", "--env", "pusht", "--checkpoint", str(tiny_checkpoint), "--episodes", "4",
            "--seed", "4", "--threads", "1", "--json", str(out)]
    assert main(argv) == 0
    assert "straight line misses" in capsys.readouterr().out
    data = json.loads(out.read_text())
    model, sim = load_checkpoint(tiny_checkpoint), PushT(image_size=32)
    episodes = make_episodes(sim, seed=4, episodes=4)  # the checkpoint's data_info size
    expected = rank_costs(model, sim, episodes, "latent").summary([e.block_moving for e in episodes])
    assert data["episodes"] == 4 and data["straight_misses"] == expected["straight_misses"]
    assert data["median_cost"] == pytest.approx(expected["median_cost"])


@pytest.mark.integration
@pytest.mark.parametrize("command", ["ranking", "mpc"])
def test_simulator_evals_refuse_a_data_file(tiny_checkpoint: Path, tmp_path: Path, capsys, command: str) -> None:
    from cape.cli import main

    argv = ["eval", command, "--checkpoint", str(tiny_checkpoint), "--data", str(tmp_path / "d.safetensors")]
    with pytest.raises(SystemExit) as exc:  # they set the simulator to each state: they offer no --data at all
        main(argv)
    assert exc.value.code == 2
    assert "unrecognized arguments: --data" in capsys.readouterr().err
