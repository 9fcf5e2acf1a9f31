"""Train/validation split by episode and action normalisation statistics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cape.data.format import Dataset


@dataclass(frozen=True)
class Split:
    train: tuple[int, ...]  # episode indices
    val: tuple[int, ...]


def split_episodes(num_episodes: int, val_fraction: float = 0.1, seed: int = 0, min_val: int = 1) -> Split:
    """A seeded random split by episode, so no frame of a validation episode is trained on."""
    if num_episodes < 2:
        raise ValueError(f"num_episodes={num_episodes}: need >= 2 episodes to split")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction={val_fraction}: must be in (0, 1)")
    order = np.random.default_rng(seed).permutation(num_episodes)
    n_val = min(num_episodes - 1, max(min_val, round(val_fraction * num_episodes)))
    return Split(train=tuple(sorted(order[n_val:].tolist())), val=tuple(sorted(order[:n_val].tolist())))


def action_stats(ds: Dataset, episodes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std (A,) of the actions used by `episodes` (the training split)."""
    rows = np.concatenate([ds.episode(i).actions for i in episodes])
    return rows.mean(axis=0).astype(np.float32), rows.std(axis=0).astype(np.float32)
