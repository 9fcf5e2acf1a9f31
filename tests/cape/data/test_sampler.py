"""GroupSampler: n_group groups of group_size samples, each group from one episode, two converging branches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cape.data import DatasetMeta, open_dataset, write_dataset
from cape.data.format import Dataset
from cape.data.sampler import GroupSampler, SamplerConfig

LENGTHS = (12, 9, 3, 15, 10)  # episode 2 is too short for H = 4 and must never be drawn
H = 4


@pytest.fixture(scope="module")
def ds(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    n = sum(LENGTHS)
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("sampler") / "d.safetensors"
    write_dataset(path, rng.integers(0, 256, (n, 4, 4, 3), dtype=np.uint8),
                  rng.normal(size=(n, 2)).astype(np.float32), np.cumsum(LENGTHS), DatasetMeta(("dx", "dy")))
    return open_dataset(path)


def episode_of(ds: Dataset, frame: torch.Tensor) -> np.ndarray:
    return np.searchsorted(ds.episode_ends, frame.numpy(), side="right")


def test_batch_shapes(ds: Dataset) -> None:
    b = GroupSampler(ds, tuple(range(5)), SamplerConfig(horizon=H, n_group=3, group_size=8)).batch(0)
    B = 24
    assert b.frame_index.shape == (2, B) and b.offsets.shape == (2, B)
    assert b.target_index.shape == (B,) and b.group.shape == (B,)
    assert b.window.shape == (B, H, 2) and b.window.dtype == torch.float32
    assert b.group.tolist() == [g for g in range(3) for _ in range(8)]


@pytest.mark.parametrize("step", range(5))
def test_branches_converge_on_target_within_one_episode(ds: Dataset, step: int) -> None:
    b = GroupSampler(ds, (0, 1, 2, 3, 4), SamplerConfig(horizon=H, n_group=4, group_size=6), seed=3).batch(step)
    k1, k2 = b.offsets
    assert (k1 != k2).all() and (b.offsets >= 0).all() and (b.offsets <= H).all()
    for i in range(2):  # each branch's context frame lies H - k before the shared target
        assert torch.equal(b.target_index, b.frame_index[i] + (H - b.offsets[i]))
    eps = episode_of(ds, b.target_index)
    assert (eps != 2).all()  # too short for the horizon
    for g in range(4):  # one episode per group, and both contexts inside it
        in_group = (b.group == g).numpy()
        assert len(set(eps[in_group])) == 1
        for i in range(2):
            assert (episode_of(ds, b.frame_index[i][in_group]) == eps[in_group][0]).all()


def test_window_is_the_recorded_actions(ds: Dataset) -> None:
    b = GroupSampler(ds, (0, 1, 3, 4), SamplerConfig(horizon=H, n_group=2, group_size=5), seed=1).batch(7)
    actions = np.asarray(ds.actions)
    for j, target in enumerate(b.target_index.tolist()):
        np.testing.assert_array_equal(b.window[j].numpy(), actions[target - H:target])


def test_only_given_episodes_are_drawn(ds: Dataset) -> None:
    s = GroupSampler(ds, (1, 4), SamplerConfig(horizon=H, n_group=3, group_size=4))
    drawn = {int(e) for step in range(10) for e in episode_of(ds, s.batch(step).target_index)}
    assert drawn == {1, 4}


def test_deterministic_in_seed_step_rank(ds: Dataset) -> None:
    cfg = SamplerConfig(horizon=H, n_group=2, group_size=4)
    a, b = GroupSampler(ds, (0, 1, 3), cfg, seed=5), GroupSampler(ds, (0, 1, 3), cfg, seed=5)
    for field in ("frame_index", "target_index", "window", "offsets"):
        assert torch.equal(getattr(a.batch(4), field), getattr(b.batch(4), field))
    assert not torch.equal(a.batch(4).target_index, a.batch(5).target_index)
    assert not torch.equal(a.batch(4).target_index, a.batch(4, rank=1).target_index)


def test_direct_pairing_offsets(ds: Dataset) -> None:
    b = GroupSampler(ds, (0, 3), SamplerConfig(horizon=H, n_group=2, group_size=4, pairing="direct")).batch(0)
    assert (b.offsets[0] == 0).all() and (b.offsets[1] == H).all()
    assert torch.equal(b.frame_index[1], b.target_index)  # branch 2 is the target frame's own state


def test_bad_config_and_no_long_episode(ds: Dataset) -> None:
    with pytest.raises(ValueError, match="pairing"):
        SamplerConfig(pairing="mixed")
    with pytest.raises(ValueError, match="must be >= 1"):
        SamplerConfig(horizon=0)
    with pytest.raises(ValueError, match="no episode has more than horizon"):
        GroupSampler(ds, (2,), SamplerConfig(horizon=H))


def test_offsets_cover_all_pairs(ds: Dataset) -> None:
    """k2 is uniform over [0, H] without k1: every ordered pair shows up."""
    s = GroupSampler(ds, (0, 3), SamplerConfig(horizon=H, n_group=4, group_size=16))
    pairs = {(int(a), int(b)) for step in range(5) for a, b in s.batch(step).offsets.T}
    assert pairs == {(a, b) for a in range(H + 1) for b in range(H + 1) if a != b}

