"""The docker tests need a tiny checkpoint (the entrypoint test serves it)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from cape import CapeConfig, CapeModel, save_checkpoint

    torch.manual_seed(0)
    return save_checkpoint(CapeModel(CapeConfig.preset("tiny")), tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")
