"""PushT's hard negatives (cape.data.negatives): each target frame re-rendered with only the block turned or moved.

The paper's negatives (temporal neighbours, other episodes, swapped actions) can all be told apart by where
the pusher is, so a model that ignores the block's pose still scores well. A target frame whose block alone
is turned by 0.2-0.8 rad (beyond the success test's π/9) or moved by 10-30 px differs from the positive in a
few hundred pixels of block outline: to rank it below the positive, the encoder must see the block's pose.

    source = PushTHardNegatives(ds, seed=0)               # or cape.data.negatives.hard_negatives_for(ds, 0)
    frames = source.frames(batch.target_index, step)      # (B, S, S, 3) uint8, the dataset's frame size
"""

from __future__ import annotations

import numpy as np
import torch
from cape_sims.pusht import GENERATOR, STATE_NAMES, PushTSim, PushTState

from cape.data.format import Dataset
from cape.data.negatives import register_hard_negatives
from cape.errors import CapeInputError

__all__ = ["PushTHardNegatives"]

TURN = (0.2, 0.8)  # rad, either sign
SHIFT = (10.0, 30.0)  # px
P_TURN = 0.7  # share of hard negatives that turn the block; the others move it


class PushTHardNegatives:
    """Renders perturbed copies of PushT dataset frames from their recorded states (deterministic in step)."""

    def __init__(self, ds: Dataset, seed: int = 0) -> None:
        info = ds.meta.info
        if info.get("generator") != GENERATOR or ds.state is None or list(info.get("state_names", [])) != list(
                STATE_NAMES):
            raise CapeInputError(f"{ds.path}: --hard-negatives re-renders frames with the PushT simulator, so it needs "
                                 "a dataset from `cape data pusht` (with its state column)", "hard_negatives")
        self.state = np.asarray(ds.state, dtype=np.float64)
        self.sim = PushTSim(image_size=int(info.get("image_size", ds.frame_shape[0])),
                            stride=int(ds.meta.frame_stride))
        self.seed = seed

    def frames(self, target_index: torch.Tensor, step: int) -> torch.Tensor:
        """target_index: (B,) frame ids -> (B, S, S, 3) uint8 renders with the block perturbed."""
        rng = np.random.default_rng([self.seed, step, 7])
        out = [self._render(self.state[int(i)], rng) for i in target_index]
        return torch.from_numpy(np.stack(out))

    def _render(self, vec: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        vec = vec.copy()
        if rng.random() < P_TURN:
            vec[4] += rng.uniform(*TURN) * rng.choice([-1.0, 1.0])
        else:
            phi = rng.uniform(-np.pi, np.pi)
            vec[2:4] += rng.uniform(*SHIFT) * np.array([np.cos(phi), np.sin(phi)])
        self.sim.set_state(PushTState(vec))
        return self.sim.render()


register_hard_negatives(GENERATOR, PushTHardNegatives)
