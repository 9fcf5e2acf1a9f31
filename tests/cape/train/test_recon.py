"""The frame decoder: `--recon-weight` trains it from pixels alone, `--init` gains it, CEM plans with it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cape import CapeConfig, CapeModel, load_checkpoint, save_checkpoint
from cape.errors import CapeInputError
from cape.plan.cem import CEMConfig, goal_tokens, model_spaces, plan
from cape.train.config import TrainConfig
from cape.train.trainer import Trainer

TINY = CapeConfig.preset("tiny")


def _cfg(steps: int, recon: float, state: float = 0.0) -> TrainConfig:
    return TrainConfig(steps=steps, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000,
                       ckpt_every=10_000, recon_weight=recon, recon_size=16, state_weight=state)


def test_config_checks_the_decoder_size() -> None:
    assert TINY.replace(recon_size=32).recon_stages == 3
    for bad in (12, 4, 256):
        with pytest.raises(ValueError, match="recon_size"):
            TINY.replace(recon_size=bad)


def test_decoder_shapes_and_a_model_without_one() -> None:
    model = CapeModel(TINY.replace(recon_size=16))
    assert model.reconstruct(torch.zeros(2, 5, TINY.d_model)).shape == (2, 5, 3, 16, 16)
    with pytest.raises(CapeInputError, match="--recon-weight"):
        CapeModel(TINY).reconstruct(torch.zeros(1, TINY.d_model))
    assert "pixels" in model_spaces(model) and "pixels" not in model_spaces(CapeModel(TINY))


def test_recon_loss_falls_and_the_decoder_is_saved(dot_data: Path, tmp_path: Path) -> None:
    trainer = Trainer(TINY, dot_data, tmp_path, _cfg(80, 1.0), pretrained=False)
    history = trainer.run(progress=False)
    own, ahead = (np.array([r[k] for r in history]) for k in ("recon_loss", "recon_pred_loss"))
    assert own[-10:].mean() < 0.5 * own[:10].mean() and ahead[-10:].mean() < 0.5 * ahead[:10].mean()
    model = load_checkpoint(tmp_path / "model.safetensors")
    assert model.config.recon_size == 16 and model.config.state_features == ()


def test_init_gains_the_heads_and_keeps_every_other_weight(dot_state_data: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    source = CapeModel(TINY)
    source.set_action_stats(torch.zeros(2), torch.full((2,), 2.0))
    path = save_checkpoint(source, tmp_path / "src.safetensors")
    trainer = Trainer(TINY, dot_state_data, tmp_path / "run", _cfg(1, 1.0, state=1.0), pretrained=False,
                      init=path)
    model = trainer.model
    assert model.config.recon_size == 16 and model.config.state_features[:2] == ("dot_x", "dot_y")
    assert any("gains state_features, recon_size" in n for n in trainer.notes)
    new = model.state_dict()
    for name, value in source.state_dict().items():  # before any step: the shared weights, bit for bit
        assert torch.equal(new[name], value), name
    assert torch.allclose(model.state_mean, torch.from_numpy(trainer.targets.mean))


def test_plan_in_pixel_space() -> None:
    torch.manual_seed(0)
    model = CapeModel(TINY.replace(recon_size=16)).eval()
    frames = torch.zeros(2, 16, 16, 3, dtype=torch.uint8)
    with torch.no_grad():
        ctx = model.context(frames)
        goal = goal_tokens(model, model.context(frames + 100), "pixels")
        assert goal.shape == (2, 3 * 16 * 16)
        cfg = CEMConfig(horizon=3, samples=16, elites=4, iterations=2, space="pixels")
        actions, info = plan(model, ctx, goal, cfg, seeds=[0, 1])
    assert actions.shape == (2, 3, 2) and torch.isfinite(info.costs).all()
    assert (info.costs[:, -1] <= info.costs[:, 0] + 1e-6).all()  # CEM keeps its best


def test_an_orient_decoder_plans_in_pixels_on_its_colour_channels() -> None:
    torch.manual_seed(0)
    model = CapeModel(TINY.replace(recon_size=16, recon_orient=True)).eval()
    frames = torch.zeros(2, 16, 16, 3, dtype=torch.uint8)
    with torch.no_grad():
        ctx = model.context(frames)
        goal = goal_tokens(model, model.context(frames + 100), "pixels")
        assert goal.shape == (2, 3 * 16 * 16)
        actions, info = plan(model, ctx, goal, CEMConfig(horizon=3, samples=16, elites=4, iterations=2,
                                                         space="pixels"), seeds=[0, 1])
    assert actions.shape == (2, 3, 2) and torch.isfinite(info.costs).all()


def test_patch_decoder_tiles_the_frame_and_trains(dot_data: Path, tmp_path: Path) -> None:
    cfg = TINY.replace(recon_size=16, recon_patches=True)  # tiny: 4 x 4 tokens, each a 4 x 4 patch
    model = CapeModel(cfg)
    tokens = torch.zeros(2, cfg.num_tokens, cfg.d_model)
    tokens[1, 5] = 1.0  # token (row 1, col 1) alone differs: only its patch may change
    out = model.recon_patches(tokens)
    assert out.shape == (2, 3, 16, 16)
    diff = (out[1] - out[0]).abs().sum(0) > 0
    assert diff[4:8, 4:8].all() and diff.sum() == 16
    with pytest.raises(ValueError, match="recon_patches and recon_orient need a frame decoder"):
        TINY.replace(recon_patches=True)
    trainer = Trainer(TINY, dot_data, tmp_path, TrainConfig(
        steps=60, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000, ckpt_every=10_000,
        recon_weight=1.0, recon_size=16, recon_patches=True), pretrained=False)
    loss = np.array([r["recon_patch_loss"] for r in trainer.run(progress=False)])
    assert loss[-10:].mean() < 0.5 * loss[:10].mean()
    assert load_checkpoint(tmp_path / "model.safetensors").config.recon_patches


def test_oriented_gradients_read_an_edges_direction_not_its_sign() -> None:
    from cape.train.frame_targets import EDGE_SCALE, oriented_gradients
    x = torch.zeros(4, 3, 8, 8)
    x[0, :, :, 4:] = 1.0  # a vertical edge: dark to light along x
    x[1, :, :, :4] = 1.0  # the same edge reversed
    x[2, :, 4:, :] = 1.0  # a horizontal edge
    out = oriented_gradients(x)
    assert out.shape == (4, 3, 8, 8)
    cos2, sin2, mag = out[:, :, 3:5, 3:5].flatten(2).mean(2).unbind(1)  # beside the edges
    assert torch.allclose(out[0], out[1])  # an edge and its reverse agree
    assert cos2[0] > 0.4 * EDGE_SCALE and cos2[2] < -0.4 * EDGE_SCALE and sin2[:3].abs().max() < 1e-4
    assert torch.allclose(mag[:3], cos2[:3].abs()) and out[3].abs().max() < 1e-3  # a flat frame: nothing


def test_orient_decoder_draws_six_channels_and_init_keeps_the_rest(dot_data: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="need a frame decoder"):
        TINY.replace(recon_orient=True)
    assert CapeModel(TINY.replace(recon_size=16, recon_orient=True)).reconstruct(
        torch.zeros(2, TINY.d_model)).shape == (2, 6, 16, 16)
    torch.manual_seed(0)
    source = CapeModel(TINY.replace(recon_size=16))  # a 3-channel decoder, as the bundled pusht has
    source.set_action_stats(torch.zeros(2), torch.full((2,), 2.0))
    path = save_checkpoint(source, tmp_path / "src.safetensors")
    cfg = TrainConfig(steps=60, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000,
                      ckpt_every=10_000, recon_weight=1.0, recon_size=16, recon_orient=True)
    trainer = Trainer(TINY, dot_data, tmp_path / "run", cfg, pretrained=False, init=path)
    assert any("gains recon_orient" in n for n in trainer.notes)
    new, last = trainer.model.state_dict(), f"recon.up.{2 * TINY.replace(recon_size=16).recon_stages - 1}.weight"
    assert new[last].shape[1] == 6 and source.state_dict()[last].shape[1] == 3
    for name, value in source.state_dict().items():  # every weight but the decoder's last layer, bit for bit
        if not name.startswith(last.rsplit(".", 1)[0]):
            assert torch.equal(new[name], value), name
    loss = np.array([r["recon_loss"] for r in trainer.run(progress=False)])
    assert loss[-10:].mean() < 0.7 * loss[:10].mean()  # the edges' maps are slower to draw than the colours
    assert load_checkpoint(tmp_path / "run" / "model.safetensors").config.recon_orient
