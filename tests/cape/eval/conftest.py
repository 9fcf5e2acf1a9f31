"""A tiny random CAPE checkpoint (horizon 5, so h = 1, 3, 5 all apply) for the eval commands."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cape import CapeConfig, CapeModel, save_checkpoint


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = CapeModel(CapeConfig.preset("tiny").replace(horizon=5))
    model.set_action_stats(torch.zeros(2), torch.full((2,), 30.0))  # PushT-like px moves
    return save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "tiny.safetensors",
                           metadata={"data_info": {"image_size": 32}})


@pytest.fixture(scope="module")
def sim():
    """The PushT environment at 32 px and the protocol's stride (skips where gym-pusht is not installed)."""
    pytest.importorskip("gym_pusht")
    from cape.envs.pusht import PushT

    return PushT(image_size=32)
