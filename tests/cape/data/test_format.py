"""Native dataset: round trip, a clear DatasetError for every bad dataset, atomic writes, split and stats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cape.data import DatasetMeta, action_stats, open_dataset, split_episodes, write_dataset
from cape.errors import DatasetError

META = DatasetMeta(action_names=("dx", "dy"), action_units="px", fps=2.0, frame_stride=5, info={"seed": 3})


def make(lengths: tuple[int, ...] = (4, 3, 5), size: int = 8, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    return {"frames": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
            "actions": rng.normal(size=(n, 2)).astype(np.float32),
            "episode_ends": np.cumsum(lengths),
            "state": rng.normal(size=(n, 5)).astype(np.float32)}


def write(path: Path, **over: object) -> Path:
    arrays = {**make(), **over}
    return write_dataset(path, arrays["frames"], arrays["actions"], arrays["episode_ends"], META,
                         state=arrays["state"])


def test_round_trip(tmp_path: Path) -> None:
    arrays = make()
    path = write(tmp_path / "d.safetensors")
    ds = open_dataset(path)
    assert (ds.num_episodes, ds.num_frames, ds.frame_shape, ds.action_dim) == (3, 12, (8, 8, 3), 2)
    assert ds.meta == META
    np.testing.assert_array_equal(ds.all_frames(), arrays["frames"])
    ep = ds.episode(1)  # frames 4..6
    np.testing.assert_array_equal(ep.frames, arrays["frames"][4:7])
    np.testing.assert_array_equal(ep.actions, arrays["actions"][4:6])  # T - 1 actions: the last row is dropped
    np.testing.assert_array_equal(ep.state, arrays["state"][4:7])
    assert ds.bounds(2) == (7, 12)
    with pytest.raises(IndexError):
        ds.episode(3)


def test_round_trip_without_state(tmp_path: Path) -> None:
    a = make()
    write_dataset(tmp_path / "d.safetensors", a["frames"], a["actions"], a["episode_ends"], META)
    ds = open_dataset(tmp_path / "d.safetensors")
    assert ds.state is None and ds.episode(0).state is None


@pytest.mark.parametrize(("over", "message"), [
    ({"frames": np.zeros((12, 8, 8, 3), np.float32)}, r"frames must be \(N, H, W, 3\) uint8"),
    ({"frames": np.zeros((12, 8, 8), np.uint8)}, r"frames must be \(N, H, W, 3\) uint8"),
    ({"frames": np.zeros((12, 8, 8, 4), np.uint8)}, r"frames must be \(N, H, W, 3\) uint8"),
    ({"actions": np.zeros((11, 2), np.float32)}, r"actions must be \(N, A\) with N = 12"),
    ({"actions": np.zeros((12, 3), np.float32)}, r"3 action names|2 action names for action dimension 3"),
    ({"state": np.zeros((10, 5), np.float32)}, r"state must be \(N, S\) with N = 12"),
    ({"episode_ends": np.array([4, 5, 12])}, r"episode 1 has 1 frames; every episode needs >= 2"),
    ({"episode_ends": np.array([], np.int64)}, r"episode_ends must be a non-empty"),
    ({"episode_ends": np.array([4, 7, 11])}, r"episode_ends\[-1\] = 11 but there are 12 frames"),
])
def test_bad_dataset_rejected_on_write(tmp_path: Path, over: dict, message: str) -> None:
    with pytest.raises(DatasetError, match=message):
        write(tmp_path / "d.safetensors", **over)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temp file left


def test_nan_action_in_used_row_rejected(tmp_path: Path) -> None:
    actions = make()["actions"]
    actions[5, 1] = np.nan  # row 5 leads from frame 5 to frame 6 of episode 1: used
    with pytest.raises(DatasetError, match=r"NaN or Inf \(first at frame 5\)"):
        write(tmp_path / "d.safetensors", actions=actions)
    actions[5, 1] = 0.0
    actions[8, 0] = np.inf
    with pytest.raises(DatasetError, match="NaN or Inf"):
        write(tmp_path / "d.safetensors", actions=actions)


def test_nan_in_ignored_last_row_is_ok(tmp_path: Path) -> None:
    actions = make()["actions"]
    actions[[3, 6, 11]] = np.nan  # the last row of each episode has no successor frame
    ds = open_dataset(write(tmp_path / "d.safetensors", actions=actions))
    assert all(np.isfinite(ds.episode(i).actions).all() for i in range(3))


def test_bad_file_on_read(tmp_path: Path) -> None:
    """Files not written by write_dataset (or damaged after) are rejected when opened."""
    from safetensors.numpy import save_file

    a = make()
    path = tmp_path / "nan.safetensors"
    a["actions"][0, 0] = np.nan
    save_file({"frames": a["frames"], "actions": a["actions"], "episode_ends": a["episode_ends"]}, str(path),
              metadata={"format": "cape-dataset", "format_version": "1",
                        "meta": '{"action_names": ["dx", "dy"]}'})
    with pytest.raises(DatasetError, match=r"nan.safetensors: actions contain NaN"):
        open_dataset(path)
    save_file({"frames": a["frames"]}, str(path), metadata={"format": "cape-dataset", "meta": "{}"})
    with pytest.raises(DatasetError, match=r"lacks tensors \['actions', 'episode_ends'\]"):
        open_dataset(path)


def test_truncated_file(tmp_path: Path) -> None:
    path = write(tmp_path / "d.safetensors")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        open_dataset(path)
    path.write_bytes(data[:5])  # cut inside the header length
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        open_dataset(path)


def test_not_a_dataset(tmp_path: Path) -> None:
    from safetensors.numpy import save_file

    other = tmp_path / "model.safetensors"
    save_file({"w": np.zeros(3, np.float32)}, str(other), metadata={"format": "cape-checkpoint"})
    with pytest.raises(DatasetError, match="is not a CAPE dataset"):
        open_dataset(other)
    text = tmp_path / "notes.txt"
    text.write_text("hello, I am not a dataset\n" * 20)
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        open_dataset(text)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"does not exist \(fix: `cape data pusht"):
        open_dataset(tmp_path / "nope.safetensors")


def test_write_is_atomic(tmp_path: Path) -> None:
    path = write(tmp_path / "sub" / "d.safetensors")
    write(path)  # overwrite in place
    assert sorted(p.name for p in path.parent.iterdir()) == ["d.safetensors"]
    open_dataset(path)


def test_split_episodes_disjoint_and_seeded() -> None:
    s = split_episodes(50, val_fraction=0.2, seed=1)
    assert len(s.val) == 10 and len(s.train) == 40
    assert not set(s.train) & set(s.val) and set(s.train) | set(s.val) == set(range(50))
    assert split_episodes(50, 0.2, seed=1) == s
    assert split_episodes(50, 0.2, seed=2) != s
    small = split_episodes(2, 0.1)
    assert len(small.val) == 1 and len(small.train) == 1
    with pytest.raises(ValueError, match="need >= 2 episodes"):
        split_episodes(1)
    with pytest.raises(ValueError, match="val_fraction"):
        split_episodes(10, val_fraction=1.0)


def test_action_stats_use_training_episodes_only(tmp_path: Path) -> None:
    a = make()
    a["actions"][:3] = 1.0  # episode 0's used rows
    a["actions"][7:11] = 100.0  # episode 2's used rows: only in validation
    ds = open_dataset(write(tmp_path / "d.safetensors", actions=a["actions"]))
    mean, std = action_stats(ds, (0, 1))
    rows = np.concatenate([a["actions"][0:3], a["actions"][4:6]])
    np.testing.assert_allclose(mean, rows.mean(0), rtol=1e-6)
    np.testing.assert_allclose(std, rows.std(0), rtol=1e-5)
    assert mean.dtype == np.float32 and (mean < 50).all()


def test_foreign_file_with_bad_frames_or_meta(tmp_path: Path) -> None:
    """A file claiming the format but written by another tool: float frames, or a broken meta header."""
    from safetensors.numpy import save_file

    a = make()
    path = tmp_path / "foreign.safetensors"
    good_meta = {"format": "cape-dataset", "meta": '{"action_names": ["dx", "dy"]}'}
    save_file({"frames": a["frames"].astype(np.float32), "actions": a["actions"],
               "episode_ends": a["episode_ends"]}, str(path), metadata=good_meta)
    with pytest.raises(DatasetError, match=r"frames must be \(N, H, W, 3\) uint8"):
        open_dataset(path)
    for meta in ({"format": "cape-dataset"}, {"format": "cape-dataset", "meta": "{not json"},
                 {"format": "cape-dataset", "meta": '{"action_names": ["dx", "dy"], "colour": 1}'}):
        save_file({"frames": a["frames"], "actions": a["actions"], "episode_ends": a["episode_ends"]}, str(path),
                  metadata=meta)
        with pytest.raises(DatasetError, match="metadata header is missing or invalid"):
            open_dataset(path)
