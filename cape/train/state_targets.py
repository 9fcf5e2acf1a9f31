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
from cape.state import dataset_state_names, pusher_mask, state_feature_names, state_features


class StateTargets:
    """Standardised features (N, F) of every frame; statistics from the training episodes only."""

    def __init__(self, ds: Dataset, train_episodes: tuple[int, ...], derived: bool = True,
                 motion_weight: float = 0.0) -> None:
        """derived: also the generator's derived features (cape.state.register_derived; PushT: the T's keypoints);
        motion_weight: see `TrainConfig.state_motion_weight`."""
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
        self.motion_weight = motion_weight
        self.moving = torch.from_numpy(~pusher_mask(self.names))
        self.mean_motion = 1.0  # set from the data: the mean one-step motion of the non-pusher features
        if motion_weight > 0 and self.moving.any():
            step = np.linalg.norm(np.diff(self.features[rows][:, self.moving].numpy(), axis=0), axis=1)
            self.mean_motion = max(float(step.mean()), 1e-6)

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
        ahead_target = self.features[ahead]  # (2B, H, F)
        weights = self._motion_weights(self.features[frame_index], ahead_target)
        pred = state_loss(read(z).flatten(0, 1), ahead_target.to(dev).flatten(0, 1), valid.flatten(),
                          None if weights is None else weights.to(dev).flatten())
        per = ((seen.detach().float() - seen_target) ** 2).mean(0)
        logs = {"state_loss": own.item(), "state_pred_loss": pred.item(), "state_worst": per.max().item(),
                "state_worst_name": self.names[int(per.argmax())]}
        return (own + pred) / 2, logs

    def _motion_weights(self, seen: torch.Tensor, ahead: torch.Tensor) -> torch.Tensor | None:
        """seen (2B, F), ahead (2B, H, F) -> (2B, H) row weights, 1 + w * motion / mean one-step motion."""
        if self.motion_weight <= 0 or not self.moving.any():
            return None
        motion = (ahead[..., self.moving] - seen[:, None, self.moving]).norm(dim=-1)
        return 1.0 + self.motion_weight * motion / self.mean_motion
