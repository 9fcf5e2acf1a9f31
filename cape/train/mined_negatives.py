"""Hard negatives mined from the data in the model's own token space: no simulator, no labels.

A from-scratch encoder on PushT keeps the pusher (the actions tell it apart) and the block's position, but not
its angle (docs/evaluation.md, issue 24): nothing in the loss needs it, since frames of an episode differ
mostly by where the pusher is. The frames it cannot tell apart are exactly the ones that differ only in what
it has not learned. So each target frame gets, as an extra InfoNCE negative, the frame of *another* training
episode whose projected state token is nearest to the target's. The search runs over a pool of random training
frames that is re-embedded every `refresh` steps. The encoder then has to separate them by what differs:
the block's pose, or anything else in the frame. This is classic hard-negative mining, and it reads nothing
but frames.

    mined = MinedNegatives(model, frames, ds, split.train, MinedConfig(count=32), seed=0)
    hard = mined.frames(batch.target_index, step)      # (count, S, S, 3) uint8, nearest other-episode frames

A resumed run re-mines its pool from the restored model at its first step, so it does not replay the
interrupted run's negatives bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cape.data.format import Dataset
from cape.model import CapeModel

__all__ = ["MinedConfig", "MinedNegatives"]


@dataclass(frozen=True)
class MinedConfig:
    count: int = 32  # targets per batch that get a mined negative (the first `count` of the batch)
    pool: int = 4096  # random training frames searched
    refresh: int = 50  # steps between re-embeddings of the pool

    def __post_init__(self) -> None:
        if not 1 <= self.count <= 4096 or not 2 <= self.pool <= 1 << 20 or self.refresh < 1:
            raise ValueError(f"count={self.count} must be in [1, 4096], pool={self.pool} in [2, 2^20], "
                             f"refresh={self.refresh} >= 1")


class MinedNegatives:
    """`frames(target_index, step)`: for the first `count` targets, the nearest other-episode frame of the pool."""

    def __init__(self, model: CapeModel, frames: torch.Tensor, ds: Dataset, episodes: list[int],
                 cfg: MinedConfig, seed: int, chunk: int = 256) -> None:
        """frames: (F, S, S, 3) uint8, every frame of `ds` at the encoder's size; episodes: the training ones."""
        self.model, self.data, self.cfg, self.seed, self.chunk = model, frames, cfg, seed, chunk
        self.episode_of = torch.from_numpy(np.repeat(np.arange(ds.num_episodes), np.diff(ds.episode_ends,
                                                                                         prepend=0)))
        self.candidates = torch.cat([torch.arange(*ds.bounds(e)) for e in episodes])
        self.pool_index: torch.Tensor | None = None
        self.pool_tokens = torch.empty(0)
        self.mined_at = -1

    def frames(self, target_index: torch.Tensor, step: int) -> torch.Tensor:
        """target_index: (B,) frame ids -> (min(B, count), S, S, 3) uint8."""
        if self.pool_index is None or step - self.mined_at >= self.cfg.refresh:
            self._embed_pool(step)
        targets = target_index[: self.cfg.count]
        sim = self._embed(targets) @ self.pool_tokens.T  # (count, pool) cosine
        same = self.episode_of[targets][:, None] == self.episode_of[self.pool_index][None, :]
        nearest = sim.masked_fill(same, float("-inf")).argmax(dim=1)
        return self.data[self.pool_index[nearest]]

    def _embed_pool(self, step: int) -> None:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + step)
        take = min(self.cfg.pool, len(self.candidates))
        self.pool_index = self.candidates[torch.randperm(len(self.candidates), generator=g)[:take]]
        self.pool_tokens, self.mined_at = self._embed(self.pool_index), step

    def _embed(self, index: torch.Tensor) -> torch.Tensor:
        """(n,) frame ids -> (n, p) unit vectors: the projected state tokens, no gradient."""
        device, m = next(self.model.parameters()).device, self.model
        with torch.no_grad():
            parts = [m.project(m.encode_state(m.context(self.data[index[i:i + self.chunk]].to(device))))
                     for i in range(0, len(index), self.chunk)]
        return torch.cat(parts).float().cpu()
