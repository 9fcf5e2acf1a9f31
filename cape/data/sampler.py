"""Goal-convergent batches: `n_group` groups x `group_size` samples, each group from one episode.

A sample is a target frame j = t + H of an episode and the H actions a_{t:t+H-1} leading to it.
Its two branches start at offsets k1 != k2 in [0, H]: branch i = (o_{t+k_i}, a_{t+k_i : t+H-1}),
so both converge on o_{t+H}; a branch with k = H has no actions left (the empty-action state of o_{t+H}).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cape.data.format import Dataset


@dataclass(frozen=True)
class SamplerConfig:
    horizon: int = 5
    n_group: int = 8
    group_size: int = 16  # paper: 16 samples per group, all from one episode
    # "goal_convergent" (the paper's pairs) or "direct": (o_t, a_{t:t+H-1}) against the state of o_{t+H},
    # the "action-visual alignment" ablation of Table 4.
    pairing: str = "goal_convergent"

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.n_group < 1 or self.group_size < 1:
            raise ValueError(f"horizon={self.horizon}, n_group={self.n_group}, group_size={self.group_size}: "
                             "all must be >= 1")
        if self.pairing not in ("goal_convergent", "direct"):
            raise ValueError(f"pairing={self.pairing!r}: expected 'goal_convergent' or 'direct'")


@dataclass
class Batch:
    """B = n_group * group_size samples; frame indices point into the dataset's frame axis."""

    frame_index: torch.Tensor  # (2, B) int64: context frame of branch 1 and branch 2
    target_index: torch.Tensor  # (B,) int64: the shared target frame o_{t+H}
    window: torch.Tensor  # (B, H, A) float32 raw actions a_{t:t+H-1}
    offsets: torch.Tensor  # (2, B) int64: k1, k2 in [0, H]
    group: torch.Tensor  # (B,) int64


class GroupSampler:
    """Draws batches deterministically from (seed, step, rank), so a resumed run sees the same batches."""

    def __init__(self, ds: Dataset, episodes: tuple[int, ...], cfg: SamplerConfig, seed: int = 0) -> None:
        self.cfg, self.seed = cfg, seed
        self.actions = np.asarray(ds.actions, dtype=np.float32)
        bounds = [ds.bounds(i) for i in episodes]
        self.bounds = [(s, e) for s, e in bounds if e - s > cfg.horizon]
        if not self.bounds:
            raise ValueError(f"no episode has more than horizon={cfg.horizon} frames; cannot sample")

    def batch(self, step: int, rank: int = 0) -> Batch:
        rng = np.random.default_rng([self.seed, step, rank])
        cfg, H = self.cfg, self.cfg.horizon
        eps = rng.choice(len(self.bounds), size=cfg.n_group, replace=len(self.bounds) < cfg.n_group)
        targets, groups = [], []
        for g, e in enumerate(eps):
            start, end = self.bounds[e]
            choices = np.arange(start + H, end)
            targets.append(rng.choice(choices, size=cfg.group_size, replace=len(choices) < cfg.group_size))
            groups.append(np.full(cfg.group_size, g))
        target = np.concatenate(targets)
        offsets = self._offsets(rng, len(target))
        t0 = target - H
        window = self.actions[t0[:, None] + np.arange(H)]  # (B, H, A)
        return Batch(torch.from_numpy(t0[None] + offsets), torch.from_numpy(target),
                     torch.from_numpy(window), torch.from_numpy(offsets), torch.from_numpy(np.concatenate(groups)))

    def _offsets(self, rng: np.random.Generator, n: int) -> np.ndarray:
        H = self.cfg.horizon
        if self.cfg.pairing == "direct":
            return np.stack([np.zeros(n, np.int64), np.full(n, H, np.int64)])
        k1 = rng.integers(0, H + 1, n)
        k2 = (k1 + rng.integers(1, H + 1, n)) % (H + 1)  # uniform over [0, H] \ {k1}
        return np.stack([k1, k2]).astype(np.int64)
