"""Fitting the state dynamics head (`cape fit-dynamics`): it learns the dot's motion from the state column
alone, leaves every other weight as it was, survives the checkpoint, and CEM plans with it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from cape import load_checkpoint
from cape.checkpoint import save_checkpoint
from cape.cli import main
from cape.config import CapeConfig
from cape.data import open_dataset
from cape.dynamics import MAX_ROLLOUT
from cape.errors import CapeInputError
from cape.model import CapeModel
from cape.plan.cem import CEMConfig, goal_tokens, model_spaces, plan
from cape.plan.costs import space_horizon
from cape.train.dynamics import DynamicsFitConfig, fit_dynamics, rollout_windows, transitions

FEATURES = ("dot_x", "dot_y", "sin(polar_angle)", "cos(polar_angle)")
FIT = DynamicsFitConfig(steps=300, batch=64, horizon=3, hidden=64, layers=2, lr=3e-3, val_every=100)


def _with_state_head() -> CapeModel:
    torch.manual_seed(0)
    return CapeModel(CapeConfig.preset("tiny").replace(state_features=FEATURES)).eval()


@pytest.fixture(scope="module")
def fitted(dot_state_data: Path) -> tuple[CapeModel, CapeModel, list[dict]]:
    torch.set_num_threads(1)
    source = _with_state_head()
    model, log = fit_dynamics(source, [open_dataset(dot_state_data)], FIT)
    return source, model, log


def test_windows_stay_inside_their_episodes() -> None:
    ends = np.array([5, 12, 14])
    assert rollout_windows(ends, (0, 2), 2).tolist() == [0, 1, 2]
    assert rollout_windows(ends, (1,), 3).tolist() == [5, 6, 7, 8]


def test_the_head_learns_the_dots_motion(fitted, dot_state_data: Path) -> None:
    """Held-out episodes: the fitted head's 3-step error is far below an unfitted one's (which moves nothing)."""
    _, model, log = fitted
    assert log[-1]["val_loss"] < 0.3 * log[0]["val_loss"] or log[-1]["val_loss"] < 0.05, log
    ds = open_dataset(dot_state_data)
    state, acts = torch.tensor(ds.state), torch.tensor(ds.actions)
    starts = torch.as_tensor(rollout_windows(ds.episode_ends, tuple(range(ds.num_episodes)), 3))
    idx = starts[:, None] + torch.arange(4)
    with torch.no_grad():
        pred = model.dynamics.rollout(state[idx[:, 0]], acts[idx[:, :-1]][:, None])[:, 0, -1]
    err = (pred[:, :2] - state[idx[:, -1], :2]).norm(dim=1).median()
    still = (state[idx[:, 0], :2] - state[idx[:, -1], :2]).norm(dim=1).median()
    assert err < 0.4 * still, (float(err), float(still))


def test_only_the_dynamics_head_is_new(fitted) -> None:
    source, model, _ = fitted
    theirs = source.state_dict()
    for key, value in model.state_dict().items():
        if not key.startswith("dynamics."):
            assert torch.equal(value, theirs[key]), key
    assert model.config.dynamics_frame == "residual" and model.config.dynamics_state == ("dot_x", "dot_y",
                                                                                           "polar_angle")
    assert "dynamics" in model_spaces(model) and "dynamics" not in model_spaces(source)


def test_the_checkpoint_keeps_the_head_and_cem_plans_with_it(fitted, tmp_path: Path) -> None:
    _, model, _ = fitted
    back = load_checkpoint(save_checkpoint(model, tmp_path / "dyn.safetensors"))
    frames = torch.randint(0, 255, (2, 16, 16, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ctx, goal_ctx = back.context(frames[:1]), back.context(frames[1:])
        acts = torch.randn(1, 5, 3, 2)
        assert torch.equal(back.predict_pose(ctx, acts), model.predict_pose(model.context(frames[:1]), acts))
    cfg = CEMConfig(horizon=3, samples=32, elites=4, iterations=3, space="dynamics")
    actions, info = plan(back, ctx, goal_tokens(back, goal_ctx, "dynamics"), cfg, seeds=[0])
    assert actions.shape == (1, 3, 2) and torch.isfinite(info.cost).all()
    assert info.costs[0, -1] <= info.costs[0, 0]


def test_planning_in_dynamics_space_without_a_head_says_how_to_fit_one() -> None:
    model = _with_state_head()
    ctx = model.context(torch.zeros(1, 16, 16, 3, dtype=torch.uint8))
    with pytest.raises(CapeInputError, match="fit-dynamics"):
        model.predict_pose(ctx, torch.zeros(1, 4, 3, 2))


def test_fitting_needs_a_state_head_and_a_state_column(dot_data: Path, dot_state_data: Path) -> None:
    with pytest.raises(CapeInputError, match="no state head"):
        fit_dynamics(CapeModel(CapeConfig.preset("tiny")), [open_dataset(dot_state_data)], FIT)
    with pytest.raises(CapeInputError, match="no state column"):
        fit_dynamics(_with_state_head(), [open_dataset(dot_data)], FIT)


def test_datasets_are_joined_end_to_end_and_must_share_their_state(dot_state_data: Path, tmp_path: Path) -> None:
    from tests.cape.train.conftest import dot_dataset

    ds = open_dataset(dot_state_data)
    both = transitions([ds, ds])
    assert both.state.shape[0] == 2 * ds.num_frames and both.episode_ends[-1] == 2 * ds.num_frames
    assert both.episode_ends[ds.num_episodes] == ds.num_frames + ds.episode_ends[0]
    other = open_dataset(dot_dataset(tmp_path / "plain.safetensors", episodes=3, with_state=False))
    with pytest.raises(CapeInputError, match="no state column"):
        transitions([ds, other])


def test_the_command_writes_a_checkpoint_that_plans(dot_state_data: Path, tmp_path: Path, capsys) -> None:
    source = save_checkpoint(_with_state_head(), tmp_path / "src.safetensors", metadata={"data_info": {"x": 1}})
    out = tmp_path / "with_dynamics.safetensors"
    assert main(["fit-dynamics", "--checkpoint", str(source), "--data", str(dot_state_data), "--out", str(out),
                 "--steps", "20", "--batch", "16", "--horizon", "2", "--hidden", "16", "--layers", "1",
                 "--val-every", "10"]) == 0
    model = load_checkpoint(out)
    meta = model.checkpoint_info.metadata
    assert meta["data_info"] == {"x": 1} and meta["dynamics_fit"]["config"]["steps"] == 20
    assert "dynamics" in model_spaces(model) and "plan with --space dynamics" in capsys.readouterr().out
    assert main(["fit-dynamics", "--checkpoint", str(source), "--data", str(dot_state_data),
                 "--out", str(tmp_path)]) != 0
    assert "ending in .safetensors" in capsys.readouterr().err


def test_the_dynamics_space_plans_past_the_decoders_horizon_up_to_its_own(fitted) -> None:
    """The MLP rolls out as far as MAX_ROLLOUT; the decoder's spaces keep the model's horizon (tiny: 4)."""
    _, model, _ = fitted
    frames = torch.randint(0, 255, (2, 16, 16, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ctx, goal_ctx = model.context(frames[:1]), model.context(frames[1:])
    H = model.config.horizon + 6
    assert space_horizon(model.config, "dynamics") == MAX_ROLLOUT > H
    assert space_horizon(model.config, "latent") == model.config.horizon
    cfg = CEMConfig(horizon=H, samples=32, elites=4, iterations=2, space="dynamics")
    actions, _ = plan(model, ctx, goal_tokens(model, goal_ctx, "dynamics"), cfg, seeds=[0])
    assert actions.shape == (1, H, 2)
    with pytest.raises(CapeInputError, match=f"max horizon {model.config.horizon} in space='latent'"):
        plan(model, ctx, goal_tokens(model, goal_ctx, "latent"), replace(cfg, space="latent"), seeds=[0])
    with pytest.raises(CapeInputError, match=f"outside \\[1, {MAX_ROLLOUT}\\]"):
        model.predict_pose(ctx, torch.zeros(1, 2, MAX_ROLLOUT + 1, 2))
