"""Low-dimensional state as regression targets: the one rule that turns a dataset's `state` column into features.

An angle is not a number a regression can fit (−π and π are the same pose), so every state dimension whose
name contains "angle" becomes two features, sin and cos; every other dimension is kept as it is. An
environment may register derived features on top (`register_derived`, keyed by the dataset's
`info["generator"]`): PushT's package adds the T's keypoints (cape/envs/pusht/features.py), which carry its
angle as positions — what a conv encoder reads best. The
feature names are written into the model's config (`CapeConfig.state_features`), so a checkpoint says what
its state head predicts.

    >>> state_feature_names(("agent_x", "block_angle"))
    ('agent_x', 'sin(block_angle)', 'cos(block_angle)')
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cape.errors import CapeInputError
from cape.plugins import discover_environments

Derive = Callable[[np.ndarray], np.ndarray]  # (N, S) raw state -> (N, k) derived features


@dataclass(frozen=True)
class Derived:
    """Features a generator's data adds to its state's own, computed from the state layout `layout`."""

    layout: tuple[str, ...]  # the state names they are computed from (a dataset of another layout gets none)
    names: tuple[str, ...]  # the k feature names
    derive: Derive


_DERIVED: dict[str, Derived] = {}  # dataset generator -> its derived features


def register_derived(generator: str, derived: Derived) -> None:
    """Make `derived` the extra state features of `generator`'s datasets (an environment package does this)."""
    known = _DERIVED.get(generator)
    if known is not None and known != derived:
        raise ValueError(f"derived features of {generator!r} are registered already ({known.names})")
    _DERIVED[generator] = derived


# The pusher's features, weighed up in the state cost so that they count as much as the block's (which
# PushT describes with 10 features: xy, sin/cos and three keypoints): its success test weighs them alike.
PUSHER_PREFIX = "agent_"


def pusher_mask(features: Sequence[str]) -> np.ndarray:
    """(F,) bool: which features describe the pusher (the rest are the block's, or the scene's)."""
    return np.array([f.startswith(PUSHER_PREFIX) for f in features], dtype=bool)


@functools.cache  # read on every CEM iteration: computed once per feature list
def cost_weights(features: tuple[str, ...]) -> np.ndarray:
    """(F,) weights of the state cost (cape.plan.cem, space "state"), summing to 1: the pusher's features
    together weigh as much as all the others; without pusher features, all alike."""
    pusher = pusher_mask(features)
    if not pusher.any() or pusher.all():
        weights = np.full(len(features), 1.0 / max(len(features), 1))
    else:
        weights = np.where(pusher, 0.5 / pusher.sum(), 0.5 / (~pusher).sum())
    weights.setflags(write=False)  # shared by every caller through the cache
    return weights


def is_angle(name: str) -> bool:
    return "angle" in name.lower()


def state_feature_names(state_names: Sequence[str], generator: str | None = None) -> tuple[str, ...]:
    """The dataset's state dimension names -> the feature names the state head predicts."""
    out: list[str] = []
    for name in state_names:
        out += [f"sin({name})", f"cos({name})"] if is_angle(name) else [name]
    return (*out, *_derived(state_names, generator)[0])


def state_features(state: np.ndarray, state_names: Sequence[str], generator: str | None = None) -> np.ndarray:
    """state: (N, S) raw -> (N, F) float32 features in `state_feature_names` order."""
    state = np.asarray(state, dtype=np.float64)
    if state.ndim != 2 or state.shape[1] != len(state_names):
        raise CapeInputError(f"state must be (N, {len(state_names)}) for names {list(state_names)}, "
                             f"got {state.shape}", "state")
    cols: list[np.ndarray] = []
    for i, name in enumerate(state_names):
        cols += [np.sin(state[:, i]), np.cos(state[:, i])] if is_angle(name) else [state[:, i]]
    names, derive = _derived(state_names, generator)
    extra = [derive(state)] if names else []
    return np.concatenate([np.stack(cols, axis=1), *extra], axis=1).astype(np.float32)


def _derived(state_names: Sequence[str], generator: str | None) -> tuple[tuple[str, ...], Callable]:
    """The generator's derived features, when its dataset has the state layout they are computed from."""
    discover_environments()
    derived = _DERIVED.get(generator or "")
    if derived is None or tuple(state_names) != derived.layout:
        return (), lambda s: s[:, :0]
    return derived.names, derived.derive


def state_from_features(features: torch.Tensor, feature_names: Sequence[str],
                        state_names: Sequence[str]) -> torch.Tensor:
    """features (..., F) raw, in `feature_names` order -> the state (..., S) in `state_names` order: an angle
    from its sin and cos, every other dimension as it is (the inverse of `state_features` on its own columns)."""
    index = {n: i for i, n in enumerate(feature_names)}
    missing = [n for n in state_names if not _readable(n, index)]
    if missing:
        raise CapeInputError(f"state {missing} cannot be read from features {list(feature_names)}", "state")
    cols = [torch.atan2(features[..., index[f"sin({n})"]], features[..., index[f"cos({n})"]]) if is_angle(n)
            else features[..., index[n]] for n in state_names]
    return torch.stack(cols, -1)


def _readable(name: str, index: dict[str, int]) -> bool:
    return {f"sin({name})", f"cos({name})"} <= index.keys() if is_angle(name) else name in index


def dataset_state_names(info: dict, state_dim: int) -> tuple[str, ...]:
    """The names in a dataset's metadata (`state_names`), or state_0.. when it has none."""
    names = info.get("state_names")
    if isinstance(names, list) and len(names) == state_dim and all(isinstance(n, str) for n in names):
        return tuple(names)
    return tuple(f"state_{i}" for i in range(state_dim))
