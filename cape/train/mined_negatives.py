"""Hard negatives mined from the data in the model's own token space: no simulator, no labels.

A from-scratch encoder on PushT keeps the pusher (the actions tell it apart) and the block's position, but not
its angle (docs/evaluation.md, issue 24): nothing in the loss needs it, since frames of an episode differ
mostly by where the pusher is. The frames it cannot tell apart are exactly the ones that differ only in what
it has not learned. So `count` target frames of each batch, spread over its groups, each bring the frame of
*another* training episode whose projected state token is nearest to theirs. Like the simulator's hard
negatives, every mined frame is an extra InfoNCE negative for every anchor (`cape.loss`). The search runs
over a pool of random training frames that is re-embedded every `refresh` steps. The encoder then has to
separate them by what differs: the block's pose, or anything else in the frame. This is classic hard-negative
mining, and it reads nothing but frames.

    mined = MinedNegatives(model, frames, ds, split.train, MinedConfig(count=32), seed=0)
    hard = mined.frames(batch.target_index, step)      # (<= count, S, S, 3) uint8, nearest other-episode frames

A resumed run re-mines its pool from the restored model at its first step, so it does not replay the
interrupted run's negatives bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cape.data.format import Dataset
from cape.errors import CapeInputError
from cape.model import CapeModel

__all__ = ["MAX_COUNT", "MinedConfig", "MinedNegatives"]


MAX_COUNT = 4096  # mined negatives per batch, at most (each is encoded with the batch)


@dataclass(frozen=True)
class MinedConfig:
    count: int = 32  # targets per batch that get a mined negative, spread evenly over the batch (so its groups)
    pool: int = 4096  # random training frames searched
    refresh: int = 50  # steps between re-embeddings of the pool

    def __post_init__(self) -> None:
        if not 1 <= self.count <= MAX_COUNT or not 2 <= self.pool <= 1 << 20 or self.refresh < 1:
            raise ValueError(f"count={self.count} must be in [1, {MAX_COUNT}], pool={self.pool} in [2, 2^20], "
                             f"refresh={self.refresh} >= 1")


class MinedNegatives:
    """`frames(target_index, step)`: for `count` of the targets, the nearest other-episode frame of the pool."""

    def __init__(self, model: CapeModel, frames: torch.Tensor, ds: Dataset, episodes: list[int],
                 cfg: MinedConfig, seed: int, chunk: int = 256) -> None:
        """frames: (F, S, S, 3) uint8, every frame of `ds` at the encoder's size; episodes: the training ones."""
        if len(episodes) < 2:
            raise CapeInputError(f"--mined-negatives needs >= 2 training episodes (it mines another episode's "
                                 f"frames), got {len(episodes)}: record more episodes", "mined_negatives")
        self.model, self.data, self.cfg, self.seed, self.chunk = model, frames, cfg, seed, chunk
        self.episode_of = torch.from_numpy(np.repeat(np.arange(ds.num_episodes), np.diff(ds.episode_ends,
                                                                                         prepend=0)))
        self.candidates = torch.cat([torch.arange(*ds.bounds(e)) for e in episodes])
        self.pool_index = torch.empty(0, dtype=torch.long)
        self.pool_tokens = torch.empty(0)
        self.mined_at: int | None = None

    def frames(self, target_index: torch.Tensor, step: int) -> torch.Tensor:
        """target_index: (B,) frame ids -> (n, S, S, 3) uint8, n <= count (a target whose pool holds only its
        own episode's frames gets none)."""
        return self.data[self.nearest(target_index, step)]

    def nearest(self, target_index: torch.Tensor, step: int) -> torch.Tensor:
        """target_index: (B,) -> (n,) frame ids: for `count` targets spread over the batch, the pool frame of
        another episode nearest in the model's projected state tokens."""
        if self.mined_at is None or step - self.mined_at >= self.cfg.refresh:
            self._embed_pool(step)
        stride = max(1, len(target_index) // self.cfg.count)  # batches are group by group: cover every group
        targets = target_index[::stride][: self.cfg.count]
        same = self.episode_of[targets][:, None] == self.episode_of[self.pool_index][None, :]
        sim = (self._embed(targets) @ self.pool_tokens.T).masked_fill(same, float("-inf"))  # (n, pool) cosine
        return self.pool_index[sim.argmax(dim=1)[~same.all(dim=1)]]

    def _embed_pool(self, step: int) -> None:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + step)
        take = min(self.cfg.pool, len(self.candidates))
        self.pool_index = self.candidates[torch.randperm(len(self.candidates), generator=g)[:take]]
        self.pool_tokens, self.mined_at = self._embed(self.pool_index), step

    def _embed(self, index: torch.Tensor) -> torch.Tensor:
        """(n,) frame ids -> (n, p) unit vectors: the projected state tokens, no gradient, eval mode."""
        m, training = self.model, self.model.training
        device = next(m.parameters()).device
        m.eval()
        try:
            with torch.no_grad():
                parts = [m.project(m.encode_state(m.context(self.data[index[i:i + self.chunk]].to(device))))
                         for i in range(0, len(index), self.chunk)]
        finally:
            m.train(training)
        return torch.cat(parts).float().cpu()
