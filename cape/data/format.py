"""CAPE's native dataset: one safetensors file a user can write from their own logs.

Tensors (replay-buffer convention, as PushT datasets use):
    frames        (N, H, W, 3) uint8   every frame of every episode, back to back
    actions       (N, A) float32       row t leads from frame t to frame t + 1 of the same episode;
                                       the last row of each episode has no successor and is ignored
    episode_ends  (E,) int64           exclusive end index of each episode in the frame axis
    state         (N, S) float32       optional low-dimensional state (e.g. agent and block pose)
Header metadata (JSON): fps, frame stride, action names and units, free-form `info`.

A dataset is at model-step granularity: with a frame stride s, one frame every s simulator steps.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open

from cape.atomic import save_safetensors_atomic
from cape.errors import DatasetError

FORMAT = "cape-dataset"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class DatasetMeta:
    action_names: tuple[str, ...]
    action_units: str = "unspecified"
    fps: float = 10.0
    frame_stride: int = 1  # simulator/recorder steps between two stored frames
    info: dict[str, Any] = field(default_factory=dict)
    # The action contract's facts that only the data's source knows (cape.contract); None = not recorded,
    # and the trainer falls back to the range the actions cover.
    action_relative: bool | None = None
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Episode:
    frames: np.ndarray  # (T, H, W, 3) uint8
    actions: np.ndarray  # (T - 1, A) float32: action t leads from frame t to frame t + 1
    state: np.ndarray | None  # (T, S) float32 or None


def write_dataset(path: str | Path, frames: np.ndarray, actions: np.ndarray, episode_ends: np.ndarray,
                  meta: DatasetMeta, state: np.ndarray | None = None) -> Path:
    """Validate and write a dataset atomically (temp file, then rename)."""
    frames, actions = np.asarray(frames), np.asarray(actions, dtype=np.float32)
    episode_ends = np.asarray(episode_ends, dtype=np.int64)
    _validate(frames, actions, episode_ends, state, meta, where="write_dataset")
    tensors = {"frames": torch.from_numpy(np.ascontiguousarray(frames)),
               "actions": torch.from_numpy(np.ascontiguousarray(actions)),
               "episode_ends": torch.from_numpy(episode_ends)}
    if state is not None:
        tensors["state"] = torch.from_numpy(np.ascontiguousarray(state, dtype=np.float32))
    header = {"format": FORMAT, "format_version": str(FORMAT_VERSION),
              "meta": json.dumps(asdict(meta), default=str)}
    path = Path(path)
    save_safetensors_atomic(tensors, path, header)
    return path


class Dataset:
    """A validated native dataset; frames are read lazily from the memory-mapped file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"dataset {self.path} does not exist (fix: `cape data pusht --out {self.path}`)")
        try:
            self._file = safe_open(str(self.path), framework="np")
            header = self._file.metadata() or {}
            keys = set(self._file.keys())
        except (SafetensorError, OSError, ValueError) as exc:
            raise DatasetError(f"{self.path} is truncated or corrupt: {exc}") from exc
        if header.get("format") != FORMAT:
            raise DatasetError(f"{self.path} is not a CAPE dataset (no '{FORMAT}' header)")
        missing = {"frames", "actions", "episode_ends"} - keys
        if missing:
            raise DatasetError(f"{self.path} lacks tensors {sorted(missing)}")
        self.meta = _read_meta(header, self.path)
        self.actions = self._file.get_tensor("actions")
        self.episode_ends = self._file.get_tensor("episode_ends")
        self.state = self._file.get_tensor("state") if "state" in keys else None
        self._frames = self._file.get_slice("frames")
        shape = tuple(self._frames.get_shape())
        # Checked on read too: a file written by another tool must fail at open, not mid-training.
        if self._frames.get_dtype() != "U8" or len(shape) != 4 or shape[-1] != 3:
            raise DatasetError(f"{self.path}: frames must be (N, H, W, 3) uint8, got {shape} "
                               f"{self._frames.get_dtype()}")
        _validate_index(shape, self.actions, self.episode_ends, self.state, self.meta, where=str(self.path))

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def num_frames(self) -> int:
        return int(self.episode_ends[-1])

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return tuple(self._frames.get_shape()[1:])  # type: ignore[return-value]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    def bounds(self, i: int) -> tuple[int, int]:
        """[start, end) frame indices of episode i."""
        if not 0 <= i < self.num_episodes:
            raise IndexError(f"episode {i} outside [0, {self.num_episodes})")
        start = int(self.episode_ends[i - 1]) if i else 0
        return start, int(self.episode_ends[i])

    def episode(self, i: int) -> Episode:
        start, end = self.bounds(i)
        state = None if self.state is None else self.state[start:end]
        return Episode(self._frames[start:end], self.actions[start:end - 1], state)

    def frame_rows(self, start: int, stop: int) -> np.ndarray:
        """Frames [start, stop) of the whole file (N, H, W, 3) uint8, read lazily; stop is clipped to the end."""
        return np.ascontiguousarray(self._frames[start:min(stop, self.num_frames)])

    def all_frames(self) -> np.ndarray:
        """(N, H, W, 3) uint8, read whole (for in-memory training)."""
        return self._file.get_tensor("frames")


def joined_episode_ends(datasets: list[Dataset]) -> np.ndarray:
    """The episode ends (E,) of `datasets` read end to end, as one frame axis (each one's rows after the last's)."""
    offsets = np.cumsum([0] + [d.num_frames for d in datasets[:-1]])
    return np.concatenate([d.episode_ends + o for d, o in zip(datasets, offsets, strict=True)])


def transition_rows(num_frames: int, episode_ends: np.ndarray) -> np.ndarray:
    """(N,) bool: the rows whose action leads to a next frame (an episode's last row is padding)."""
    used = np.ones(num_frames, dtype=bool)
    used[episode_ends - 1] = False
    return used


def open_dataset(path: str | Path) -> Dataset:
    """Open and validate a native dataset file."""
    return Dataset(path)


def _read_meta(header: dict[str, str], path: Path) -> DatasetMeta:
    try:
        meta = json.loads(header["meta"])
        for key in ("action_names", "action_low", "action_high"):
            if meta.get(key) is not None:
                meta[key] = tuple(meta[key])
        return DatasetMeta(**meta)
    except (KeyError, TypeError, ValueError) as exc:  # missing, malformed or unknown metadata fields
        raise DatasetError(f"{path}: the dataset metadata header is missing or invalid: {exc!r}") from exc


def _validate(frames: np.ndarray, actions: np.ndarray, ends: np.ndarray, state: np.ndarray | None,
              meta: DatasetMeta, where: str) -> None:
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise DatasetError(f"{where}: frames must be (N, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    _validate_index(frames.shape, actions, ends, state, meta, where)


def _validate_index(frame_shape: tuple[int, ...], actions: np.ndarray, ends: np.ndarray,
                    state: np.ndarray | None, meta: DatasetMeta, where: str) -> None:
    n = frame_shape[0]
    if actions.ndim != 2 or actions.shape[0] != n:
        raise DatasetError(f"{where}: actions must be (N, A) with N = {n} frames, got {actions.shape}")
    if len(meta.action_names) != actions.shape[1]:
        raise DatasetError(f"{where}: {len(meta.action_names)} action names for action dimension {actions.shape[1]}")
    for name, bound in (("action_low", meta.action_low), ("action_high", meta.action_high)):
        if bound is not None and len(bound) != actions.shape[1]:
            raise DatasetError(f"{where}: {name} has {len(bound)} values for action dimension {actions.shape[1]}")
    if state is not None and (state.ndim != 2 or state.shape[0] != n):
        raise DatasetError(f"{where}: state must be (N, S) with N = {n}, got {state.shape}")
    if ends.ndim != 1 or len(ends) == 0:
        raise DatasetError(f"{where}: episode_ends must be a non-empty 1-D array, got shape {ends.shape}")
    lengths = np.diff(np.concatenate([[0], ends]))
    if (lengths < 2).any():
        bad = int(np.argmax(lengths < 2))
        raise DatasetError(f"{where}: episode {bad} has {lengths[bad]} frames; every episode needs >= 2")
    if int(ends[-1]) != n:
        raise DatasetError(f"{where}: episode_ends[-1] = {int(ends[-1])} but there are {n} frames")
    used = transition_rows(n, ends)
    if not np.isfinite(actions[used]).all():
        row = int(np.argmax(~np.isfinite(actions).all(axis=1) & used))
        raise DatasetError(f"{where}: actions contain NaN or Inf (first at frame {row})")
