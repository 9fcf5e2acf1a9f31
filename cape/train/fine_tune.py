"""`--init`: whether the checkpoint's action statistics fit the new data, and the heads it gains.

A fine-tuned model keeps the statistics its action embedding was learned in. On data whose actions are on
another scale (a std of 34 against the checkpoint's 154) every action looks ~4x smaller to the model than
in its training; the trainer then says so, and `--renormalize-actions` takes the new data's statistics.
"""

from __future__ import annotations

import numpy as np

from cape.config import CapeConfig
from cape.model import CapeModel

STATS_FACTOR = 2.0  # a std ratio (either way), or 1 + a mean shift in checkpoint stds, beyond this warns


def stats_gap(old_mean: np.ndarray, old_std: np.ndarray, new_mean: np.ndarray, new_std: np.ndarray) -> float:
    """The largest per-dimension gap: max(std ratio either way, 1 + |mean shift| / old std); 1.0 = identical."""
    old_std, new_std = np.maximum(old_std, 1e-6), np.maximum(new_std, 1e-6)
    ratio = np.maximum(old_std / new_std, new_std / old_std)
    shift = 1.0 + np.abs(new_mean - old_mean) / old_std
    return float(np.max(np.maximum(ratio, shift)))


def stats_warning(init: str, old: tuple[np.ndarray, np.ndarray], new: tuple[np.ndarray, np.ndarray]) -> str | None:
    """One line naming both statistics when they are `STATS_FACTOR` apart or more; None when they fit."""
    gap = stats_gap(*old, *new)
    if gap < STATS_FACTOR:
        return None
    return (f"--init {init} normalises actions with mean {_fmt(old[0])} std {_fmt(old[1])}, this data's are "
            f"mean {_fmt(new[0])} std {_fmt(new[1])} ({gap:.1f}x apart): the model keeps the checkpoint's; "
            "pass --renormalize-actions to use the data's")


def _fmt(x: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in np.asarray(x, dtype=np.float64)) + "]"


def with_heads(model: CapeModel, config: CapeConfig, fresh: tuple[str, ...] = ()) -> CapeModel:
    """A copy of `model` under `config`, which adds heads (a state head, a frame decoder): every weight the two
    configs share is kept bit for bit, the new heads start untrained; statistics, contract and info come along.
    `fresh`: name prefixes of heads that start untrained even where the old model has them (a refit)."""
    out = CapeModel(config)
    own = out.state_dict()
    kept = {k: v for k, v in model.state_dict().items()
            if k in own and own[k].shape == v.shape and not k.startswith(fresh)}
    out.load_state_dict(kept, strict=False)
    out.set_action_contract(model.action_contract)
    out.checkpoint_info = getattr(model, "checkpoint_info", None)
    return out.train()
