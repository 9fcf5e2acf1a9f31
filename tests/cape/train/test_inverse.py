"""Fitting the inverse dynamics head (`cape fit-inverse`): from frames and actions alone it learns the actions
between two of the model's state tokens, keeps every other weight, survives the checkpoint, and plans."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

from cape import load_checkpoint
from cape.bounds import Bounds
from cape.checkpoint import save_checkpoint
from cape.cli import main
from cape.config import CapeConfig
from cape.data import open_dataset
from cape.errors import CapeInputError
from cape.eval.policies import InversePolicy, MPCOptions
from cape.model import CapeModel
from cape.plan.inverse import plan_inverse
from cape.train.config import TrainConfig
from cape.train.inverse import InverseFitConfig, branch_pairs, encode_tokens, fit_inverse, goal_windows
from cape.train.trainer import Trainer

FIT = InverseFitConfig(steps=800, batch=128, hidden=64, layers=2, lr=3e-3, val_every=100, val_pairs=500)


def _tiny() -> CapeModel:
    torch.manual_seed(0)
    return CapeModel(CapeConfig.preset("tiny")).eval()


@pytest.fixture(scope="module")
def fitted(dot_data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[CapeModel, CapeModel, list[dict]]:
    """A tiny model trained 150 steps on the dot (its tokens then hold where the dot is), and its fitted head."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    run = tmp_path_factory.mktemp("inverse_run")
    cfg = TrainConfig(steps=150, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000,
                      ckpt_every=10_000)
    Trainer(CapeConfig.preset("tiny"), dot_data, run, cfg, pretrained=False).run(progress=False)
    source = load_checkpoint(run / "model.safetensors")
    model, log = fit_inverse(source, [open_dataset(dot_data)], FIT)
    return source, model, log


def test_goal_windows_stay_inside_their_episodes() -> None:
    starts, ends = goal_windows(np.array([5, 12, 14]), (0, 2))
    assert starts.tolist() == [0, 1, 2, 3, 12] and ends.tolist() == [5, 5, 5, 5, 14]


def test_the_head_learns_the_actions_between_two_frames(fitted, dot_data: Path) -> None:
    """One step apart, the action is the dot's move: the proposal lands far closer to it than no move does.
    (Over h steps of random actions only their sum is determined, so the loss itself has a floor.)"""
    _, model, log = fitted
    assert log[-1]["val_loss"] < log[0]["val_loss"], log
    data = encode_tokens(model, [open_dataset(dot_data)])
    starts, _ = goal_windows(data.episode_ends, tuple(range(len(data.episode_ends))))
    t = torch.as_tensor(starts)
    with torch.no_grad():
        pred = model.propose(data.z[t], data.z[t + 1], torch.ones_like(t))[:, 0]
    err = (model.denormalize_actions(pred) - model.denormalize_actions(data.actions[t])).norm(dim=1).median()
    still = model.denormalize_actions(data.actions[t]).norm(dim=1).median()
    assert err < 0.75 * still, (float(err), float(still))


def test_only_the_head_is_new(fitted) -> None:
    source, model, _ = fitted
    old = source.state_dict()
    for name, value in model.state_dict().items():
        if not name.startswith("inverse."):
            assert torch.equal(value, old[name]), name
    assert model.config.inverse_hidden == FIT.hidden and model.config.inverse_layers == FIT.layers


def test_checkpoint_keeps_the_head(fitted, tmp_path: Path) -> None:
    _, model, _ = fitted
    back = load_checkpoint(save_checkpoint(model, tmp_path / "inv.safetensors"))
    z, goal = torch.randn(3, model.config.d_model), torch.randn(3, model.config.d_model)
    steps = torch.tensor([1, 2, 3])
    with torch.no_grad():
        assert torch.equal(back.propose(z, goal, steps), model.propose(z, goal, steps))


def test_plan_inverse_returns_h_bounded_actions(fitted, dot_data: Path) -> None:
    _, model, _ = fitted
    frames = torch.from_numpy(open_dataset(dot_data).episode(0).frames[:3])
    with torch.no_grad():
        ctx, goal = model.context(frames[:2]), model.context(frames[1:3])
    actions, info = plan_inverse(model, ctx, goal, 2, bounds=Bounds([-0.5, -0.5], [0.5, 0.5]))
    assert actions.shape == (2, 2, 2) and info.plan.shape == (2, 2, 2) and info.cost.shape == (2,)
    assert float(actions.abs().max()) <= 0.5 and torch.all(info.std == 0)
    with pytest.raises(CapeInputError, match="steps=0"):
        plan_inverse(model, ctx, goal, 0)
    with pytest.raises(CapeInputError, match="1 goal images for 2 current"):
        plan_inverse(model, ctx, goal.select(slice(0, 1)), 2)
    goal.tokens = torch.full_like(goal.tokens, float("nan"))
    goal.kv = None
    with pytest.raises(CapeInputError, match="NaN"):
        plan_inverse(model, ctx, goal, 2)


def test_a_model_without_the_head_says_how_to_fit_one() -> None:
    model = _tiny()
    with pytest.raises(CapeInputError, match="cape fit-inverse"):
        model.propose(torch.zeros(1, 32), torch.zeros(1, 32), torch.tensor([1]))


def test_steps_outside_the_horizon_are_refused(fitted) -> None:
    _, model, _ = fitted
    d = model.config.d_model
    with pytest.raises(CapeInputError, match="integers in"):
        model.propose(torch.zeros(1, d), torch.zeros(1, d), torch.tensor([model.config.horizon + 1]))


def test_encode_tokens_refuses_other_actions(dot_data: Path) -> None:
    model = CapeModel(CapeConfig.preset("tiny").replace(action_dim=3, action_names=("a", "b", "c"))).eval()
    with pytest.raises(CapeInputError, match="2-D actions"):
        encode_tokens(model, [open_dataset(dot_data)])


def test_cli_fits_and_records_the_fit(dot_data: Path, tmp_path: Path) -> None:
    src = save_checkpoint(_tiny(), tmp_path / "src.safetensors")
    out = tmp_path / "inv.safetensors"
    assert main(["fit-inverse", "--checkpoint", str(src), "--data", str(dot_data), "--out", str(out), "--steps",
                 "20", "--batch", "32", "--hidden", "32", "--layers", "1", "--val-every", "10",
                 "--val-pairs", "64"]) == 0
    with safe_open(str(out), framework="pt") as f:
        meta = json.loads(f.metadata()["metadata"])
    assert meta["inverse_fit"]["config"]["steps"] == 20 and meta["inverse_fit"]["final"]["step"] == 20
    assert load_checkpoint(out).config.inverse_hidden == 32


def test_the_inverse_policy_plays_the_schedule(fitted, dot_data: Path) -> None:
    """At model step t it proposes the steps left to the goal and returns the schedule's m of them; it refuses a
    prefix (an overlapping latency), which it cannot plan after."""
    _, model, _ = fitted
    frames = open_dataset(dot_data).episode(0).frames
    policy = InversePolicy(model, MPCOptions(planner="inverse", execute=2), seed=0)
    policy.reset(None, frames[5])  # type: ignore[arg-type]  # the episode record is not read
    assert policy.act(frames[0], 0).shape == (2, 2) and policy.act(frames[0], 4).shape == (1, 2)
    assert policy.cost()[0] == 2
    with pytest.raises(CapeInputError, match="prefix"):
        policy.act(frames[0], 0, prefix=np.zeros((1, 2), np.float32))
    with pytest.raises(CapeInputError, match="planner='nope'"):
        MPCOptions(planner="nope")


def test_branch_pairs_name_the_actions_between_the_branches() -> None:
    state = torch.arange(6, dtype=torch.float32)[:, None].expand(6, 4)  # (2B, d), B = 3: row = its index
    actions = torch.arange(2 * 3 * 5 * 2, dtype=torch.float32).view(2, 3, 5, 2)
    offsets = torch.tensor([[0, 3, 2], [2, 1, 2]])  # sample 2's branches start at one frame: no pair
    z, goal, steps, acts = branch_pairs(state, actions, offsets)
    assert steps.tolist() == [2, 2]
    assert z[:, 0].tolist() == [0.0, 4.0] and goal[:, 0].tolist() == [3.0, 1.0]  # early, then late branch rows
    assert torch.equal(acts, torch.stack([actions[0, 0], actions[1, 1]]))


def test_training_with_the_inverse_loss_adds_and_trains_the_head(dot_data: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(steps=150, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000,
                      ckpt_every=10_000, inverse_weight=1.0, inverse_hidden=32)
    history = Trainer(CapeConfig.preset("tiny"), dot_data, tmp_path, cfg, pretrained=False).run(progress=False)
    inv = np.array([r["inverse_loss"] for r in history])
    assert np.isfinite(inv).all() and inv[-30:].mean() < inv[:30].mean() - 0.2, (inv[:30].mean(), inv[-30:].mean())
    assert load_checkpoint(tmp_path / "model.safetensors").config.inverse_hidden == 32
