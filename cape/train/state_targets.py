"""Targets of the auxiliary state loss: every frame's standardised state features, looked up per batch.

The state token of a branch's context frame f regresses the features of f; the prediction after the
branch's j-th action (j = 1..length) regresses those of frame f + j, so the head reads both what the model
sees and what it predicts.
"""

from __future__ import annotations

import numpy as np
import torch

from cape.data.format import Dataset
from cape.errors import CapeInputError
from cape.loss import state_loss
from cape.state import dataset_state_names, state_feature_names, state_features


class StateTargets:
    """Standardised features (N, F) of every frame; statistics from the training episodes only."""

    def __init__(self, ds: Dataset, train_episodes: tuple[int, ...], derived: bool = True) -> None:
        """derived: also the generator's derived features (cape.state.DERIVED; PushT: the T's keypoints)."""
        if ds.state is None:
            raise CapeInputError(f"{ds.path}: --state-weight needs a dataset with a `state` column; regenerate "
                                 "it with `cape data pusht`, or pass --state-key to `cape data lerobot`",
                                 "state_weight")
        state = np.asarray(ds.state)
        self.state_names = dataset_state_names(ds.meta.info, state.shape[1])
        generator = ds.meta.info.get("generator") if derived else None
        self.names = state_feature_names(self.state_names, generator)
        feats = state_features(state, self.state_names, generator)
        rows = np.concatenate([np.arange(*ds.bounds(i)) for i in train_episodes])
        self.mean, self.std = feats[rows].mean(axis=0), np.maximum(feats[rows].std(axis=0), 1e-6)
        self.features = torch.from_numpy((feats - self.mean) / self.std)

    def loss(self, read: torch.nn.Module, frame_index: torch.Tensor, lengths: torch.Tensor, state: torch.Tensor,
             z: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """frame_index: (2B,) branch context frames; lengths: (2B,); state: (2B, d); z: (2B, H, d)."""
        dev, H = state.device, z.shape[1]
        # look targets up on the CPU, where the table lives, and move only the rows the batch needs
        frame_index = frame_index.cpu()
        ahead = (frame_index[:, None] + torch.arange(1, H + 1)).clamp(max=len(self.features) - 1)  # (2B, H)
        valid = (torch.arange(H)[None] < lengths.cpu()[:, None]).to(dev)
        seen, seen_target = read(state), self.features[frame_index].to(dev)
        own = state_loss(seen, seen_target)
        pred = state_loss(read(z).flatten(0, 1), self.features[ahead].to(dev).flatten(0, 1), valid.flatten())
        per = ((seen.detach().float() - seen_target) ** 2).mean(0)
        logs = {"state_loss": own.item(), "state_pred_loss": pred.item(), "state_worst": per.max().item(),
                "state_worst_name": self.names[int(per.argmax())]}
        return (own + pred) / 2, logs
