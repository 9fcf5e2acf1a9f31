"""Hard negatives a simulator can make for a dataset: target frames re-rendered with the objects perturbed.

Only an environment that owns a simulator can render them, so each registers its maker for its generator
(`register_hard_negatives`; PushT's: cape/envs/pusht/hard_negatives.py) and `cape train --hard-negatives`
asks for the dataset's (`hard_negatives_for`).

    source = hard_negatives_for(ds, seed=0)
    frames = source.frames(batch.target_index, step)      # (B, S, S, 3) uint8, the dataset's frame size
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import torch

from cape.data.format import Dataset
from cape.errors import CapeInputError
from cape.plugins import discover_environments

__all__ = ["HardNegatives", "hard_negatives_for", "register_hard_negatives"]


class HardNegatives(Protocol):
    def frames(self, target_index: torch.Tensor, step: int) -> torch.Tensor:
        """target_index: (B,) frame ids -> (B, S, S, 3) uint8 renders with the objects perturbed (the same for
        the same step: a resumed run draws alike)."""


Maker = Callable[[Dataset, int], HardNegatives]  # (dataset, seed) -> its hard negatives
_MAKERS: dict[str, Maker] = {}  # dataset generator -> the maker


def register_hard_negatives(generator: str, maker: Maker) -> None:
    if generator in _MAKERS and _MAKERS[generator] is not maker:
        raise ValueError(f"hard negatives of {generator!r} are registered already ({_MAKERS[generator]!r})")
    _MAKERS[generator] = maker


def hard_negatives_for(ds: Dataset, seed: int) -> HardNegatives:
    """The hard negatives of `ds`'s generator (its maker checks the dataset holds what it renders from)."""
    discover_environments()
    generator = str(ds.meta.info.get("generator", ""))
    if generator not in _MAKERS:
        raise CapeInputError(f"{ds.path}: --hard-negatives re-renders frames with a simulator, and the data's "
                             f"generator {generator or '(none recorded)'!r} has none: generate the data with "
                             f"`cape data ENV` for one of {sorted(_MAKERS)}", "hard_negatives")
    return _MAKERS[generator](ds, seed)
