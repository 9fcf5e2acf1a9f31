"""Fitting the keypoint net (`cape fit-keypoints`): from frames alone its points come to follow the moving dot, only
the net is new, the checkpoint keeps it, and the inverse head fitted after reads the points and plans."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

from cape import load_checkpoint
from cape.checkpoint import save_checkpoint
from cape.cli import main
from cape.config import CapeConfig
from cape.data import open_dataset
from cape.errors import CapeInputError
from cape.eval.probe import run_probe
from cape.keypoints import keypoint_names, spatial_moments, spatial_softmax
from cape.model import CapeModel
from cape.plan.cem import CEMConfig, goal_tokens, model_default_space, model_spaces, plan
from cape.plan.costs import state_tokens
from cape.plan.inverse import model_default_planner, plan_inverse
from cape.state import state_features
from cape.train import keypoints as keypoints_fit
from cape.train.config import TrainConfig
from cape.train.dynamics import DynamicsFitConfig, fit_dynamics, rollout_windows
from cape.train.fine_tune import with_heads
from cape.train.inverse import InverseFitConfig, encode_tokens, fit_inverse
from cape.train.keypoints import (
    KeypointFitConfig,
    fit_keypoint_dynamics,
    fit_keypoints,
    frame_pairs,
    keypoint_transitions,
    overlap,
    point_scale,
)
from cape.train.trainer import Trainer

FIT = KeypointFitConfig(steps=300, batch=32, keypoints=2, width=16, val_every=50, lr=3e-3, sigma=0.2)


def _tiny(**changes: object) -> CapeModel:
    torch.manual_seed(0)
    return CapeModel(CapeConfig.preset("tiny").replace(**changes)).eval()


@pytest.fixture(scope="module")
def fitted(dot_state_data: Path) -> tuple[CapeModel, CapeModel, list[dict]]:
    source = _tiny()
    model, log = fit_keypoints(source, [open_dataset(dot_state_data)], FIT)
    return source, model, log


def test_pairs_stay_in_their_episode_within_the_gap() -> None:
    ends = np.array([5, 12, 30])
    src, tgt = frame_pairs(ends, (0, 2), np.random.default_rng(0), 2000, 3)
    episode = np.searchsorted(ends, src, side="right")
    assert set(episode.tolist()) == {0, 2} and np.array_equal(episode, np.searchsorted(ends, tgt, side="right"))
    gap = np.abs(tgt - src)
    assert gap.max() <= 3 and (gap > 0).mean() > 0.8  # only the episodes' ends clip a pair to one frame


def test_the_points_follow_the_dot(fitted, dot_state_data: Path) -> None:
    """No label is read, yet a linear probe reads the dot's position from the 2 points far better than from the
    untrained model's state token."""
    source, model, log = fitted
    assert log[-1]["val_loss"] < 0.5 * log[0]["val_loss"], log
    ds = open_dataset(dot_state_data)
    names = ("dot_x", "dot_y", "polar_angle")
    after = run_probe(model, ds.episode, list(range(ds.num_episodes)), names, sites=("state", "keypoints"))
    before = run_probe(source, ds.episode, list(range(ds.num_episodes)), names, sites=("state", "keypoints"))
    assert "keypoints" not in before.r2
    xy_after, xy_before = after.r2["keypoints"][:2], before.r2["state"][:2]
    assert min(xy_after) > 0.8 and min(xy_after) > max(xy_before) + 0.2, (after.r2, before.r2)


def test_only_the_net_is_new_and_the_inverse_head_is_dropped(fitted) -> None:
    source, model, _ = fitted
    old = source.state_dict()
    for name, value in model.state_dict().items():
        if not name.startswith("keypoints."):
            assert torch.equal(value, old[name]), name
    assert model.config.keypoints == 2 and model.config.keypoint_width == 16
    assert model.config.plan_state_dim == model.config.d_model + 4


def test_a_model_with_an_inverse_head_loses_it(dot_data: Path) -> None:
    cfg = KeypointFitConfig(steps=2, batch=4, keypoints=2, width=8, val_every=1, val_pairs=4)
    model, _ = fit_keypoints(_tiny(inverse_hidden=16), [open_dataset(dot_data)], cfg)
    assert model.config.inverse_hidden == 0 and not hasattr(model, "inverse")


def test_checkpoint_keeps_the_net(fitted, dot_data: Path, tmp_path: Path) -> None:
    _, model, _ = fitted
    back = load_checkpoint(save_checkpoint(model, tmp_path / "kp.safetensors"))
    frames = torch.from_numpy(open_dataset(dot_data).episode(0).frames[:4])
    with torch.no_grad():
        points = model.context(frames).keypoints
        assert points.shape == (4, 2, 2) and float(points.abs().max()) <= 1.0
        assert torch.equal(back.context(frames).keypoints, points)


def test_the_plan_state_needs_the_images(fitted, dot_data: Path) -> None:
    _, model, _ = fitted
    frames = torch.from_numpy(open_dataset(dot_data).episode(0).frames[:3])
    with torch.no_grad():
        ctx = model.context(frames)
        state = model.plan_state(ctx)
        assert state.shape == (3, model.config.plan_state_dim)
        assert torch.equal(state[:, model.config.d_model:], ctx.keypoints.flatten(1))
        assert torch.equal(model.plan_state(ctx.select(slice(1, 3))), state[1:])
        with pytest.raises(CapeInputError, match=r"model\.context"):
            model.plan_state(model.context_from_features(model.features(frames)))


def test_the_inverse_head_reads_the_points_and_plans(fitted, dot_data: Path) -> None:
    _, model, _ = fitted
    ds = open_dataset(dot_data)
    inv, _ = fit_inverse(model, [ds], InverseFitConfig(steps=40, batch=64, hidden=32, layers=1, val_every=20,
                                                         val_pairs=128))
    assert inv.config.keypoints == 2 and torch.equal(inv.keypoints.net[0].weight, model.keypoints.net[0].weight)
    assert encode_tokens(inv, [ds]).z.shape[1] == model.config.plan_state_dim
    frames = torch.from_numpy(ds.episode(0).frames[:3])
    with torch.no_grad():
        actions, info = plan_inverse(inv, inv.context(frames[:2]), inv.context(frames[1:3]), 2)
    assert actions.shape == (2, 2, 2) and torch.isfinite(info.cost).all()


def test_training_refuses_the_end_to_end_inverse_loss_on_a_keypoint_model(fitted, dot_data: Path,
                                                                          tmp_path: Path) -> None:
    _, model, _ = fitted
    init = save_checkpoint(model, tmp_path / "kp.safetensors")
    cfg = TrainConfig(steps=2, n_group=2, group_size=4, inverse_weight=1.0, inverse_hidden=16)
    with pytest.raises(CapeInputError, match="fit-inverse"):
        Trainer(CapeConfig.preset("tiny"), dot_data, tmp_path / "run", cfg, pretrained=False, init=init)


def test_the_moments_give_a_sharp_map_no_spread_and_two_modes_a_wide_one() -> None:
    maps = torch.full((1, 3, 5, 5), -1e4)
    maps[0, 0, 1, 3] = 0.0  # one mode: x = 0.5, y = -0.5
    maps[0, 1, 0, 0] = maps[0, 1, 4, 4] = 0.0  # two modes at opposite corners: the centre, far from both
    maps[0, 2] = 0.0  # flat
    points, spread = spatial_moments(maps)
    assert torch.allclose(points[0, 0], torch.tensor([0.5, -0.5])) and float(spread[0, 0]) < 1e-6
    assert torch.allclose(points[0, 1], torch.zeros(2), atol=1e-6) and float(spread[0, 1]) == pytest.approx(2.0)
    assert float(spread[0, 2]) == pytest.approx(2 * 0.5, rel=1e-5)  # (1 + .25 + 0 + .25 + 1) / 5 per axis
    assert torch.equal(spatial_softmax(maps), points)


def test_the_overlap_is_one_for_coinciding_points_and_vanishes_apart() -> None:
    together, apart = torch.zeros(2, 3, 2), torch.tensor([[[-0.9, 0.0], [0.0, 0.0], [0.9, 0.0]]])
    assert float(overlap(together, 0.1)) == pytest.approx(1.0)
    assert float(overlap(apart, 0.1)) < 1e-8 and float(overlap(apart[:, :1], 0.1)) == 0.0


def test_the_priors_sharpen_the_heatmaps(fitted, dot_state_data: Path) -> None:
    """The concentration prior brings the heatmaps' spread below the plain fit's, and the points still
    follow the dot (the redraw loss falls as much)."""
    log = fitted[2]
    cfg = dataclasses.replace(FIT, concentration=0.1, separation=0.1)
    _, prior_log = fit_keypoints(_tiny(), [open_dataset(dot_state_data)], cfg)
    assert prior_log[-1]["val_spread"] < 0.7 * log[-1]["val_spread"], (prior_log[-1], log[-1])
    assert prior_log[-1]["val_loss"] < 0.5 * prior_log[0]["val_loss"], prior_log


@pytest.mark.parametrize(("field", "value", "match"), [
    ("keypoints", 0, "keypoints=0"), ("gap", 0, "gap=0"), ("sigma", 0.0, "sigma=0.0"),
    ("val_fraction", 1.0, "val_fraction"), ("concentration", -1.0, "concentration=-1.0"),
    ("separation", float("nan"), "separation=nan")])
def test_the_fit_config_says_what_is_wrong(field: str, value: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        KeypointFitConfig(**{field: value})


def test_the_model_config_bounds_the_net() -> None:
    with pytest.raises(ValueError, match="keypoints=65"):
        CapeConfig.preset("tiny").replace(keypoints=65)
    with pytest.raises(ValueError, match="keypoint_width=12"):
        CapeConfig.preset("tiny").replace(keypoints=2, keypoint_width=12)


def test_cli_fits_and_records_the_fit(dot_data: Path, tmp_path: Path) -> None:
    src = save_checkpoint(_tiny(), tmp_path / "src.safetensors")
    out = tmp_path / "kp.safetensors"
    assert main(["fit-keypoints", "--checkpoint", str(src), "--data", str(dot_data), "--out", str(out), "--steps",
                 "6", "--batch", "8", "--keypoints", "3", "--width", "8", "--val-every", "3", "--val-pairs",
                 "16"]) == 0
    with safe_open(str(out), framework="pt") as f:
        meta = json.loads(f.metadata()["metadata"])
    assert meta["keypoint_fit"]["config"]["keypoints"] == 3 and meta["keypoint_fit"]["final"]["step"] == 6
    assert load_checkpoint(out).config.keypoints == 3


DYN = DynamicsFitConfig(steps=1200, batch=64, horizon=1, hidden=64, layers=2, val_every=300, allow_robot_state=True)


@pytest.fixture(scope="module")
def with_dynamics(fitted, dot_data: Path) -> tuple[CapeModel, list[dict]]:
    return fit_keypoint_dynamics(fitted[1], [open_dataset(dot_data)], DYN)


def test_points_that_only_follow_the_robot_are_refused(fitted, dot_data: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Points that each action moves by itself, as a robot's own state: a head over them would plan the straight
    line, so the fit refuses them unless told."""
    real = keypoint_transitions(fitted[1], [open_dataset(dot_data)])
    moves = 0.01 * real.actions.repeat(1, 2)  # (M, 2K): row t's action moves both points from t to t + 1
    robot = moves.cumsum(0) - moves
    monkeypatch.setattr(keypoints_fit, "keypoint_transitions",
                        lambda model, datasets, **_: dataclasses.replace(real, state=robot))
    with pytest.raises(CapeInputError, match="robot's own"):
        fit_keypoint_dynamics(fitted[1], [open_dataset(dot_data)], dataclasses.replace(DYN, allow_robot_state=False))


def test_the_keypoint_dynamics_head_predicts_the_next_points(with_dynamics, dot_data: Path) -> None:
    model, log = with_dynamics
    assert log[-1]["val_loss"] < log[0]["val_loss"], log
    data = keypoint_transitions(model, [open_dataset(dot_data)])
    starts = rollout_windows(data.episode_ends, tuple(range(len(data.episode_ends))), 1)
    with torch.no_grad():
        pred = model.keypoint_dynamics(data.state[starts], data.actions[starts])
    after = data.state[starts + 1]
    err, still = (pred - after).abs().mean(), (data.state[starts] - after).abs().mean()
    assert err < 0.8 * still, (float(err), float(still))  # the tiny net's points are noisy: a floor under err


def test_a_keypoint_dynamics_model_plans_in_the_keypoints_space_by_default(with_dynamics, dot_data: Path) -> None:
    """The default space and planner; a plan one step ahead moves the dot the way its recorded action did."""
    model, _ = with_dynamics
    assert model_default_space(model.config) == "keypoints" and "keypoints" in model_spaces(model)
    assert model_default_planner(model.config.replace(inverse_hidden=16)) == "cem"
    ds = open_dataset(dot_data)
    agree = []
    for e in range(6):
        ep = ds.episode(e)
        frames = torch.from_numpy(ep.frames)
        with torch.no_grad():
            goal = goal_tokens(model, model.context(frames[2:3]), "keypoints")
            actions, info = plan(model, model.context(frames[:1]), goal, CEMConfig(horizon=2, space="keypoints"),
                                 seeds=[e])
        agree.append(float(torch.nn.functional.cosine_similarity(actions[0].sum(0), torch.from_numpy(
            ep.actions[:2].sum(0)), dim=0)))
        assert info.cost.shape == (1,) and torch.isfinite(info.cost).all()
    assert np.median(agree) > 0.5, agree


def test_the_keypoints_space_needs_points_from_images(with_dynamics, fitted, dot_data: Path) -> None:
    model, _ = with_dynamics
    frames = torch.from_numpy(open_dataset(dot_data).episode(0).frames[:2])
    with torch.no_grad():
        bare = model.context_from_features(model.features(frames))
        with pytest.raises(CapeInputError, match="no keypoints in this context"):
            goal_tokens(model, bare, "keypoints")
        with pytest.raises(CapeInputError, match="from images, not from tokens"):
            state_tokens(model, model.encode_state(model.context(frames)), "keypoints")
        with pytest.raises(CapeInputError, match="fit-dynamics --keypoints"):
            fitted[1].predict_keypoints(fitted[1].context(frames), torch.zeros(2, 1, 2, 2))
    assert "keypoints" not in model_spaces(fitted[1])


def test_keypoint_dynamics_refuses_a_model_without_points_and_a_named_frame(fitted, dot_data: Path) -> None:
    with pytest.raises(CapeInputError, match="cape fit-keypoints"):
        fit_keypoint_dynamics(_tiny(), [open_dataset(dot_data)], DYN)
    with pytest.raises(CapeInputError, match="residual frame"):
        fit_keypoint_dynamics(fitted[1], [open_dataset(dot_data)], dataclasses.replace(DYN, frame="pusht"))
    wide = fitted[1].config.replace(action_dim=3, action_names=("a", "b", "c"))
    with pytest.raises(CapeInputError, match="2-D actions, the model 3-D"):
        keypoint_transitions(CapeModel(wide), [open_dataset(dot_data)])


def test_cli_fits_keypoint_dynamics(fitted, dot_data: Path, tmp_path: Path) -> None:
    src = save_checkpoint(fitted[1], tmp_path / "kp.safetensors")
    out = tmp_path / "kpdyn.safetensors"
    assert main(["fit-dynamics", "--keypoints", "--allow-robot-state", "--checkpoint", str(src), "--data",
                 str(dot_data), "--out", str(out), "--steps", "4", "--batch", "8", "--hidden", "16", "--layers", "1",
                 "--val-every", "2", "--horizon", "2"]) == 0
    with safe_open(str(out), framework="pt") as f:
        meta = json.loads(f.metadata()["metadata"])
    assert meta["keypoint_dynamics_fit"]["config"]["steps"] == 4
    back = load_checkpoint(out)
    assert back.config.keypoint_dynamics_hidden == 16 and back.config.keypoints == fitted[1].config.keypoints


DOT_FEATURES = ("dot_x", "dot_y", "sin(polar_angle)", "cos(polar_angle)")


@pytest.fixture(scope="module")
def with_state(fitted, dot_state_data: Path) -> tuple[CapeModel, CapeModel]:
    """(the keypoint model given a state head over the dot's state, the same with a keypoint dynamics head that
    rolls that state out beside the points)."""
    ds = open_dataset(dot_state_data)
    model = with_heads(fitted[1], fitted[1].config.replace(state_features=DOT_FEATURES)).eval()
    feats = torch.from_numpy(state_features(ds.state, ("dot_x", "dot_y", "polar_angle")))
    model.set_state_stats(feats.mean(0), feats.std(0))
    return model, fit_keypoint_dynamics(model, [ds], dataclasses.replace(DYN, with_state=True))[0]


def test_with_state_the_transitions_carry_the_standardised_state(with_state, dot_state_data: Path) -> None:
    model, _ = with_state
    ds = open_dataset(dot_state_data)
    data = keypoint_transitions(model, [ds], with_state=True)
    assert data.names == (*keypoint_names(2), *DOT_FEATURES) and data.state.shape == (ds.num_frames, 8)
    feats = torch.from_numpy(state_features(ds.state, ("dot_x", "dot_y", "polar_angle")))
    assert torch.allclose(data.state[:, 4:], (feats - model.state_mean) / model.state_std)
    assert torch.equal(data.state[:, :4], keypoint_transitions(model, [ds]).state)


def test_with_state_the_head_predicts_the_state_and_plans_over_it(with_state, dot_state_data: Path,
                                                                  tmp_path: Path) -> None:
    _, model = with_state
    ds = open_dataset(dot_state_data)
    data = keypoint_transitions(model, [ds], with_state=True)
    starts = rollout_windows(data.episode_ends, tuple(range(len(data.episode_ends))), 1)
    with torch.no_grad():
        pred = model.keypoint_dynamics(data.state[starts], data.actions[starts])[:, 4:6]  # dot_x, dot_y
    after, now = data.state[starts + 1, 4:6], data.state[starts, 4:6]
    assert (pred - after).abs().mean() < 0.5 * (now - after).abs().mean()
    frames = torch.from_numpy(ds.episode(0).frames[:3])
    with torch.no_grad():
        ctx = model.context(frames[:1])
        assert model.keypoint_state(ctx).shape == (1, 8)
        assert torch.equal(model.keypoint_state(ctx)[:, :4], model.context_keypoints(ctx))
        goal = goal_tokens(model, model.context(frames[2:3]), "keypoints")
        actions, info = plan(model, ctx, goal, CEMConfig(horizon=2, space="keypoints"), seeds=[0])
    assert goal.shape == (1, 8) and actions.shape == (1, 2, 2) and torch.isfinite(info.cost).all()
    back = load_checkpoint(save_checkpoint(model, tmp_path / "ws.safetensors"))
    assert back.config.keypoint_with_state
    with torch.no_grad():
        assert torch.equal(back.keypoint_state(back.context(frames[:1])), model.keypoint_state(ctx))


def test_with_state_needs_a_state_head_and_the_keypoints(fitted, dot_state_data: Path) -> None:
    ds = open_dataset(dot_state_data)
    with pytest.raises(CapeInputError, match="state head"):
        fit_keypoint_dynamics(fitted[1], [ds], dataclasses.replace(DYN, with_state=True))
    with pytest.raises(CapeInputError, match="--keypoints"):
        fit_dynamics(_tiny(state_features=DOT_FEATURES), [ds], DynamicsFitConfig(steps=2, with_state=True))
    with pytest.raises(ValueError, match="keypoint_with_state needs"):
        CapeConfig.preset("tiny").replace(keypoints=2, keypoint_dynamics_hidden=8, keypoint_with_state=True)


def test_the_dynamics_loss_counts_every_point_in_one_unit() -> None:
    """A point that sits still (std 0.01) is not blown up to weigh as a moving one (std 0.7); state columns after
    the points keep their own std."""
    torch.manual_seed(0)
    state = torch.cat([0.7 * torch.randn(4000, 2), 0.01 * torch.randn(4000, 2), 3.0 * torch.randn(4000, 1)], 1)
    scale = point_scale(state, points=4)
    assert torch.allclose(scale[:4], torch.full((4,), ((0.7**2 + 0.01**2) / 2) ** 0.5), rtol=0.05)
    assert float(scale[4]) == pytest.approx(3.0, rel=0.05)


def test_the_fitted_keypoint_head_uses_the_shared_point_unit(with_dynamics) -> None:
    scale = with_dynamics[0].keypoint_dynamics.scale
    assert torch.equal(scale, scale[:1].expand_as(scale))
