"""`cape eval actions` end to end on a tiny random model; the score by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gym_pusht")

from cape.cli import main
from cape.eval.actions import draw_pairs, score
from cape.eval.sources import generate_episodes


def test_score_hand_computed() -> None:
    truth = np.array([[[10.0, -20.0], [0.0, 30.0]]])  # (P=1, H=2, A=2) px
    s = score(np.zeros_like(truth), truth, dims=2, scale=512.0)
    assert s.l1_raw == pytest.approx(15.0)
    assert s.l1_normalised == pytest.approx(15.0 / 512)
    assert s.action_score == pytest.approx(800 * (0.1 - 15.0 / 512))
    assert score(truth + 100.0, truth, 2, 512.0).action_score == 0.0  # E above 0.1: floored at 0
    assert score(truth, truth, 2, 512.0).action_score == pytest.approx(80.0)  # perfect: the maximum
    assert score(truth * 0, truth, 1, 1.0).l1_raw == pytest.approx(5.0)  # first dim only
    assert s.net_l1_raw == pytest.approx((10.0 + 10.0) / 2)  # net moves (10, 10) vs 0
    swapped = truth[:, ::-1]  # the same steps in another order: per-step error, no net error
    assert score(swapped, truth, 2, 512.0).net_l1_raw == 0.0 < score(swapped, truth, 2, 512.0).l1_raw


@pytest.mark.integration
def test_pairs_are_consistent_with_their_episode() -> None:
    episodes = generate_episodes(seed=3, episodes=2, steps=6, image_size=32)
    trajs = episodes.trajectories
    pairs = draw_pairs(episodes, [0, 1], horizon=3, n=5, seed=0)
    assert len(pairs) == 5
    for p in pairs:
        matches = [(e, t) for e, tr in enumerate(trajs) for t in range(4) if np.array_equal(tr.frames[t], p.start)]
        e, t = matches[0]
        assert np.array_equal(trajs[e].frames[t + 3], p.goal)
        assert np.array_equal(trajs[e].actions[t:t + 3], p.actions)


@pytest.mark.integration
def test_end_to_end_json(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "a.json"
    argv = ["eval", "actions", "--checkpoint", str(tiny_checkpoint), "--episodes", "2", "--pairs", "3",
            "--steps", "5", "--samples", "16", "--iterations", "2", "--elites", "4", "--json", str(out)]
    assert main(argv) == 0
    assert "Action Score" in capsys.readouterr().out
    data = json.loads(out.read_text())
    for method in ("cape", "zero_action"):
        assert set(data[method]) == {"l1_raw", "l1_normalised", "action_score", "net_l1_raw"}
        assert data[method]["l1_normalised"] == pytest.approx(data[method]["l1_raw"] / 512)
    assert data["pairs"] == 3 and data["scale"] == 512.0 and "px" in data["units"]
    assert data["options"]["space"] == "latent"


def test_projected_space_plans_differently(tiny_checkpoint: Path, tmp_path: Path) -> None:
    base = ["eval", "actions", "--checkpoint", str(tiny_checkpoint), "--episodes", "2", "--pairs", "3",
            "--steps", "5", "--samples", "16", "--iterations", "2", "--elites", "4"]
    runs = {}
    for space in ("latent", "projected"):
        assert main([*base, "--space", space, "--json", str(tmp_path / f"{space}.json")]) == 0
        runs[space] = json.loads((tmp_path / f"{space}.json").read_text())
    assert runs["projected"]["options"]["space"] == "projected"
    assert runs["projected"]["cape"]["l1_raw"] != runs["latent"]["cape"]["l1_raw"]
    assert runs["projected"]["zero_action"] == runs["latent"]["zero_action"]  # same pairs


def test_bf16_plans_with_cast_weights(tiny_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "bf16.json"
    argv = ["eval", "actions", "--checkpoint", str(tiny_checkpoint), "--episodes", "2", "--pairs", "3",
            "--steps", "5", "--samples", "16", "--iterations", "2", "--elites", "4", "--bf16", "--json", str(out)]
    assert main(argv) == 0
    data = json.loads(out.read_text())
    assert data["options"]["bf16"] is True and data["cape"]["l1_raw"] > 0
