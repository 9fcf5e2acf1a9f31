"""The auxiliary state head: `--state-weight` trains it, the checkpoint keeps it, CEM plans in its space."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cape import load_checkpoint
from cape.cli import main
from cape.config import CapeConfig
from cape.errors import CapeInputError
from cape.eval.probe import run_probe
from cape.plan.cem import CEMConfig, goal_tokens, model_spaces, plan
from cape.train.config import TrainConfig
from cape.train.trainer import Trainer

TINY = CapeConfig.preset("tiny")


def _cfg(steps: int, weight: float) -> TrainConfig:
    return TrainConfig(steps=steps, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000,
                       ckpt_every=10_000, state_weight=weight)


def test_state_loss_falls_and_the_head_is_saved(dot_state_data: Path, tmp_path: Path) -> None:
    trainer = Trainer(TINY, dot_state_data, tmp_path, _cfg(150, 1.0), pretrained=False)
    history = trainer.run(progress=False)
    loss = np.array([r["state_loss"] for r in history])
    assert loss[-10:].mean() < 0.5 * loss[:10].mean(), (loss[:10].mean(), loss[-10:].mean())
    assert {"state_pred_loss", "state_worst", "state_worst_name"} <= set(history[-1])
    model = load_checkpoint(tmp_path / "model.safetensors")
    names = ("dot_x", "dot_y", "sin(polar_angle)", "cos(polar_angle)")
    assert model.config.state_features == names
    assert torch.allclose(model.state_mean, torch.from_numpy(trainer.targets.mean))
    assert float(model.state_std.min()) > 0 and "state" in model_spaces(model)


def test_the_head_reads_the_dot_better_than_an_untrained_one(dot_state_data: Path, tmp_path: Path) -> None:
    from cape.data import open_dataset

    ds = open_dataset(dot_state_data)
    names = ("dot_x", "dot_y", "polar_angle")
    trained = Trainer(TINY, dot_state_data, tmp_path / "a", _cfg(150, 1.0), pretrained=False)
    trained.run(progress=False)
    untrained = Trainer(TINY, dot_state_data, tmp_path / "b", _cfg(1, 1.0), pretrained=False)
    r2 = [run_probe(t.model.eval(), ds.episode, list(range(24)), names, sites=("state",)).r2["state"]
          for t in (trained, untrained)]
    assert np.mean(r2[0][:2]) > 0.8 and np.mean(r2[0][:2]) > np.mean(r2[1][:2]) + 0.1, r2


def test_plan_in_state_space(dot_state_data: Path, tmp_path: Path) -> None:
    trainer = Trainer(TINY, dot_state_data, tmp_path, _cfg(5, 1.0), pretrained=False)
    model = trainer.model.eval()
    frames = torch.zeros(2, 16, 16, 3, dtype=torch.uint8)
    with torch.no_grad():
        ctx = model.context(frames)
        goal = goal_tokens(model, model.context(frames + 100), "state")
    assert goal.shape == (2, 4)
    actions, info = plan(model, ctx, goal, CEMConfig(horizon=3, samples=16, elites=4, iterations=2,
                                                      space="state"), seeds=[0, 1])
    assert actions.shape == (2, 3, 2) and torch.isfinite(info.costs).all() and (info.costs >= 0).all()
    with pytest.raises(CapeInputError, match="goal tokens must be"):
        plan(model, ctx, goal[:, :3], CEMConfig(horizon=3, samples=16, elites=4, space="state"))


def test_state_space_needs_a_state_head(dot_data: Path, tmp_path: Path) -> None:
    model = Trainer(TINY, dot_data, tmp_path, _cfg(1, 0.0), pretrained=False).model.eval()
    assert "state" not in model_spaces(model) and not hasattr(model, "state_head")
    with torch.no_grad(), pytest.raises(CapeInputError, match="no state head"):
        goal_tokens(model, model.context(torch.zeros(1, 16, 16, 3, dtype=torch.uint8)), "state")


def test_state_weight_needs_a_state_column(dot_data: Path, tmp_path: Path) -> None:
    with pytest.raises(CapeInputError, match="state` column"):
        Trainer(TINY, dot_data, tmp_path, _cfg(1, 1.0), pretrained=False)
    with pytest.raises(ValueError, match="state_weight"):
        TrainConfig(state_weight=-1.0)


def test_cli_state_weight(dot_state_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["train", "--preset", "tiny", "--data", str(dot_state_data), "--out", str(out), "--steps", "3",
                 "--n-group", "2", "--group-size", "4", "--no-pretrained", "--state-weight", "2"]) == 0
    model = load_checkpoint(out / "model.safetensors")
    assert len(model.config.state_features) == 4
    assert model.checkpoint_info.metadata["train"]["state_weight"] == 2.0


def test_motion_weights_favour_rows_where_the_state_moves(dot_state_data: Path) -> None:
    from cape.data import open_dataset
    from cape.train.state_targets import StateTargets

    ds = open_dataset(dot_state_data)
    assert StateTargets(ds, (0, 1, 2), motion_weight=0.0)._motion_weights(torch.zeros(2, 4), torch.zeros(2, 3, 4)) \
        is None
    targets = StateTargets(ds, (0, 1, 2), motion_weight=2.0)
    seen = torch.zeros(2, 4)
    ahead = torch.zeros(2, 3, 4)
    ahead[1, :, 0] = torch.tensor([1.0, 2.0, 3.0]) * targets.mean_motion  # row 1 moves 1, 2, 3 mean steps
    w = targets._motion_weights(seen, ahead)
    assert torch.allclose(w[0], torch.ones(3)) and torch.allclose(w[1], torch.tensor([3.0, 5.0, 7.0]))
    with pytest.raises(ValueError, match="state_motion_weight"):
        TrainConfig(state_weight=1.0, state_motion_weight=-1.0)
