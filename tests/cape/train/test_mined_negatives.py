"""cape.train.mined_negatives: the nearest other-episode frame in the model's token space, from frames alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cape import CapeConfig, CapeModel
from cape.data.format import open_dataset
from cape.errors import CapeInputError
from cape.train.config import TrainConfig
from cape.train.frames import FrameSource
from cape.train.mined_negatives import MinedConfig, MinedNegatives
from cape.train.trainer import Trainer


def mined(dot_data: Path, cfg: MinedConfig, episodes: list[int] | None = None
          ) -> tuple[MinedNegatives, CapeModel, torch.Tensor]:
    torch.manual_seed(0)
    model = CapeModel(CapeConfig.preset("tiny"))
    ds = open_dataset(dot_data)
    frames = FrameSource(model, ds).data
    episodes = list(range(ds.num_episodes)) if episodes is None else episodes
    return MinedNegatives(model, frames, ds, episodes, cfg, seed=0), model, frames


def test_each_negative_is_the_nearest_frame_of_another_episode(dot_data: Path) -> None:
    source, model, frames = mined(dot_data, MinedConfig(count=4, pool=10_000, refresh=5))
    targets = torch.tensor([0, 13, 30, 100, 5])  # the fifth is past `count`
    got = source.frames(targets, step=0)
    assert got.shape == (4, *frames.shape[1:]) and got.dtype == torch.uint8
    with torch.no_grad():
        tokens = model.project(model.encode_state(model.context(frames)))  # every frame: the pool holds them all
    episode = source.episode_of
    for row, t in enumerate(targets[:4]):
        sim = (tokens @ tokens[t]).masked_fill(episode == episode[t], float("-inf"))
        assert torch.equal(got[row], frames[int(sim.argmax())])


def test_the_pool_is_redrawn_every_refresh_steps_and_alike_for_a_step(dot_data: Path) -> None:
    source, _, _ = mined(dot_data, MinedConfig(count=2, pool=16, refresh=3))
    targets = torch.tensor([1, 50])
    source.frames(targets, step=0)
    first = source.pool_index.clone()
    source.frames(targets, step=2)
    assert torch.equal(source.pool_index, first)  # within `refresh` steps: the same pool
    source.frames(targets, step=3)
    assert not torch.equal(source.pool_index, first)
    again, _, _ = mined(dot_data, MinedConfig(count=2, pool=16, refresh=3))
    again.frames(targets, step=3)
    assert torch.equal(again.pool_index, source.pool_index)  # the draw depends on the seed and step only


def test_targets_are_spread_over_the_batch_and_the_pool_stays_in_the_training_episodes(dot_data: Path) -> None:
    train = [1, 4, 7, 9]
    source, _, _ = mined(dot_data, MinedConfig(count=2, pool=10_000), episodes=train)
    targets = torch.tensor([source.candidates[i] for i in range(0, 40, 5)])  # 8 targets of the training frames
    picked = source.nearest(targets, step=0)
    assert len(picked) == 2 and set(source.episode_of[source.pool_index].tolist()) == set(train)
    mined_for = source.episode_of[targets[[0, 4]]]  # count 2 of 8: every fourth target
    assert (source.episode_of[picked] != mined_for).all() and mined_for[0] != mined_for[1]


def test_one_training_episode_is_refused(dot_data: Path) -> None:
    with pytest.raises(CapeInputError, match="needs >= 2 training episodes"):
        mined(dot_data, MinedConfig(), episodes=[3])


def test_config_and_flags_are_checked() -> None:
    with pytest.raises(ValueError, match="count=0"):
        MinedConfig(count=0)
    with pytest.raises(ValueError, match="not with hard_negatives"):
        TrainConfig(mined_negatives=8, hard_negatives=True)


def test_training_with_mined_negatives(dot_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sizes: list[int] = []
    frames = MinedNegatives.frames

    def counted(self: MinedNegatives, target_index: torch.Tensor, step: int) -> torch.Tensor:
        out = frames(self, target_index, step)
        sizes.append(len(out))
        return out

    monkeypatch.setattr(MinedNegatives, "frames", counted)
    cfg = TrainConfig(steps=3, n_group=2, group_size=4, warmup=1, log_every=1, val_every=10_000,
                      ckpt_every=10_000, mined_negatives=4)
    history = Trainer(CapeConfig.preset("tiny"), dot_data, tmp_path, cfg, pretrained=False).run(progress=False)
    assert len(history) == 3 and np.isfinite([r["loss"] for r in history]).all()
    assert sizes == [4, 4, 4]  # every step brought its 4 mined negatives
