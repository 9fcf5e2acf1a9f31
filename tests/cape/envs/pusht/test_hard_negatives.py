"""Hard negatives: PushT frames re-rendered with only the block perturbed, used as extra negatives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")

from cape.config import CapeConfig
from cape.data import open_dataset
from cape.envs.pusht.hard_negatives import PushTHardNegatives
from cape.envs.recording import GeneratorConfig, generate_dataset
from cape.train.config import TrainConfig
from cape.train.trainer import Trainer

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def pusht_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pusht") / "p.safetensors"
    cfg = GeneratorConfig(episodes=4, steps=8, image_size=32, workers=1, seed=3)
    generate_dataset("pusht", cfg, out, progress=False)
    return out


def test_only_the_block_changes_and_the_draw_is_reproducible(pusht_data: Path) -> None:
    ds = open_dataset(pusht_data)
    source = PushTHardNegatives(ds, seed=0)
    index = torch.tensor([0, 5, 20])
    frames = source.frames(index, step=3)
    assert frames.shape == (3, 32, 32, 3) and frames.dtype == torch.uint8
    assert torch.equal(frames, source.frames(index, step=3)) and not torch.equal(frames, source.frames(index, 4))
    original = torch.from_numpy(ds.all_frames()[index.numpy()])
    changed = (frames.int() - original.int()).abs().sum(-1) > 30  # (3, 32, 32)
    assert (changed.flatten(1).sum(1) > 0).all()  # every copy differs...
    assert (changed.flatten(1).float().mean(1) < 0.25).all()  # ...in the block's pixels, not everywhere


def test_training_with_hard_negatives(pusht_data: Path, tmp_path: Path) -> None:
    cfg = TrainConfig(steps=3, n_group=2, group_size=4, warmup=1, log_every=1, val_every=10_000,
                      ckpt_every=10_000, hard_negatives=True)
    history = Trainer(CapeConfig.preset("tiny"), pusht_data, tmp_path, cfg, pretrained=False).run(progress=False)
    assert len(history) == 3 and np.isfinite([r["loss"] for r in history]).all()
    assert (tmp_path / "model.safetensors").is_file()
