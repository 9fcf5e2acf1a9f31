"""Low-dimensional state as regression targets: the one rule that turns a dataset's `state` column into features.

An angle is not a number a regression can fit (−π and π are the same pose), so every state dimension whose
name contains "angle" becomes two features, sin and cos; every other dimension is kept as it is. The feature
names are written into the model's config (`CapeConfig.state_features`), so a checkpoint says what its state
head predicts.

    >>> state_feature_names(("agent_x", "block_angle"))
    ('agent_x', 'sin(block_angle)', 'cos(block_angle)')
"""

from __future__ import annotations

import numpy as np

from cape.errors import CapeInputError


def is_angle(name: str) -> bool:
    return "angle" in name.lower()


def state_feature_names(state_names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The dataset's state dimension names -> the feature names the state head predicts."""
    out: list[str] = []
    for name in state_names:
        out += [f"sin({name})", f"cos({name})"] if is_angle(name) else [name]
    return tuple(out)


def state_features(state: np.ndarray, state_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """state: (N, S) raw -> (N, F) float32 features, angles as sin/cos (`state_feature_names` order)."""
    state = np.asarray(state, dtype=np.float64)
    if state.ndim != 2 or state.shape[1] != len(state_names):
        raise CapeInputError(f"state must be (N, {len(state_names)}) for names {list(state_names)}, "
                             f"got {state.shape}", "state")
    cols: list[np.ndarray] = []
    for i, name in enumerate(state_names):
        cols += [np.sin(state[:, i]), np.cos(state[:, i])] if is_angle(name) else [state[:, i]]
    return np.stack(cols, axis=1).astype(np.float32)


def dataset_state_names(info: dict, state_dim: int) -> tuple[str, ...]:
    """The names in a dataset's metadata (`state_names`), or state_0.. when it has none."""
    names = info.get("state_names")
    if isinstance(names, list) and len(names) == state_dim and all(isinstance(n, str) for n in names):
        return tuple(names)
    return tuple(f"state_{i}" for i in range(state_dim))
