"""The latent prediction loss with SIGReg: the statistic, the branch pairs, and a run whose forecast improves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cape import CapeConfig
from cape.train.config import TrainConfig
from cape.train.latent_prediction import prediction_pairs, sigreg
from cape.train.trainer import Trainer

TINY = CapeConfig.preset("tiny")


def _gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def test_sigreg_is_small_for_a_standard_gaussian_and_large_otherwise() -> None:
    x = torch.randn(512, 32, generator=_gen())
    gauss = sigreg(x, 128, _gen()).item()
    assert gauss < 3.0
    for bad in (3 * x, x + 1, torch.full_like(x, 0.1), x * torch.linspace(0, 1, 32)):  # wide, shifted, collapsed
        assert sigreg(bad, 128, _gen()).item() > 20 * gauss


def test_sigreg_gradient_pulls_a_collapsed_batch_apart() -> None:
    x = (0.01 * torch.randn(256, 16, generator=_gen())).requires_grad_()
    before = x.detach().std().item()
    opt = torch.optim.Adam([x], lr=0.02)
    for _ in range(50):
        opt.zero_grad()
        sigreg(x, 64, _gen()).backward()
        opt.step()
    assert x.detach().std().item() > 10 * before


def test_the_earlier_branch_forecasts_the_later_branch_state() -> None:
    B, H, d = 4, 5, 3
    state = torch.arange(2 * B * d, dtype=torch.float32).view(2 * B, d)
    z = torch.randn(2 * B, H, d, generator=_gen())
    offsets = torch.tensor([[0, 3, 5, 1], [2, 1, 0, 4]])  # sample 0: branch 1 at t+0, branch 2 at t+2, ...
    predicted, target = prediction_pairs(state, z, offsets)
    expected = [(z[0, 1], state[B]), (z[B + 1, 1], state[1]), (z[B + 2, 4], state[2]), (z[3, 2], state[B + 3])]
    for b, (p, t) in enumerate(expected):
        assert torch.equal(predicted[b], p) and torch.equal(target[b], t), b


def test_config_rejects_out_of_range_weights() -> None:
    for bad in ({"predict_weight": -1.0}, {"sigreg_weight": 101.0}, {"sigreg_directions": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrainConfig(**bad)


def _run(data: Path, out: Path, sigreg_weight: float) -> tuple[np.ndarray, np.ndarray]:
    cfg = TrainConfig(steps=60, n_group=4, group_size=8, lr=3e-3, warmup=10, log_every=1, val_every=10_000,
                      ckpt_every=10_000, predict_weight=1.0, sigreg_weight=sigreg_weight, sigreg_directions=64)
    history = Trainer(TINY, data, out, cfg, pretrained=False).run(progress=False)
    return tuple(np.array([r[k] for r in history]) for k in ("predict_loss", "sigreg"))


def test_training_with_it_lowers_the_forecast_error_and_spreads_the_tokens(dot_data: Path, tmp_path: Path) -> None:
    mse, reg = _run(dot_data, tmp_path / "with", 0.1)
    _, unregularised = _run(dot_data, tmp_path / "without", 0.0)
    assert np.isfinite(mse).all() and np.isfinite(reg).all()
    assert mse[-10:].mean() < 0.5 * mse[:10].mean()
    assert reg[-10:].mean() < 0.9 * unregularised[-10:].mean()  # same seed and batches: only SIGReg differs
