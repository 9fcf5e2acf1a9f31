"""`cape train`'s settings: the optimiser and schedule, the batch, validation and checkpoint cadence, and the weight
of each auxiliary loss (the paper's objective alone when every weight is 0)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from cape.train.inverse import InverseFitConfig
from cape.train.mined_negatives import MAX_COUNT

__all__ = ["TrainConfig"]


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    n_group: int = 8  # groups per batch (per process); batch = n_group * group_size
    group_size: int = 16
    lr: float = 1e-4  # paper: AdamW, lr 1e-4, weight decay 1e-4, cosine schedule
    weight_decay: float = 1e-4
    warmup: int = 100  # linear warm-up steps before the cosine decay
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    bf16: bool = False  # bf16 autocast for the forward pass
    swap_negatives: bool = True
    pairing: str = "goal_convergent"
    val_every: int = 500
    val_episodes: int = 20
    ckpt_every: int = 500
    log_every: int = 10
    seed: int = 0
    val_fraction: float = 0.1
    # Weight of the auxiliary state regression (cape/train/state_targets.py); 0 = the paper's objective.
    state_weight: float = 0.0
    state_derived: bool = True  # also regress the generator's derived state features (PushT: T keypoints)
    # target frames re-rendered with the objects perturbed, as negatives (the data's environment renders them:
    # cape.data.negatives; PushT's turn or move the block)
    hard_negatives: bool = False
    # N targets of a batch, spread over its groups, each bring the nearest other-episode frame in the model's own
    # token space as an extra negative (cape/train/mined_negatives.py: frames only, no simulator); 0 = none
    mined_negatives: int = 0
    # Weight of the frame reconstruction (cape/train/frame_targets.py): pixels only; needs a model with a frame
    # decoder (`recon_size`, added to an --init checkpoint that has none); 0 = none.
    recon_weight: float = 0.0
    recon_size: int = 32  # side of the redrawn frames when a decoder is added
    recon_patches: bool = False  # also a patch decoder: each context token redraws its patch (cape.heads)
    recon_orient: bool = False  # the frame decoder also redraws the frames' oriented-gradient maps (frame_targets)
    # a pixel weighs 1 + w x its distance from the data's average frame: what moves counts more (frame_targets)
    recon_foreground: float = 0.0
    # predicted-state rows weigh 1 + w * (how far the non-pusher features move, over its mean): the rare pushes
    # that move the block count more than the many steps where it stays put (0 = every row alike)
    state_motion_weight: float = 0.0
    # Weight of the latent prediction loss (cape/train/latent_prediction.py, LeWM): each sample's earlier
    # branch forecasts the later branch's state token, MSE, no stop-gradient; 0 = none.
    predict_weight: float = 0.0
    sigreg_weight: float = 0.1  # with predict_weight: SIGReg on the state tokens, against collapse (LeWM: 0.1)
    sigreg_directions: int = 256  # random 1-D slices SIGReg tests per step
    # Weight of the inverse dynamics loss (cape.inverse, PLDM's auxiliary): the earlier branch's and the later
    # branch's state tokens name the actions between them, end to end into the encoder; 0 = none.
    inverse_weight: float = 0.0
    inverse_hidden: int = InverseFitConfig.hidden  # the head's width when the run adds one

    def __post_init__(self) -> None:
        if self.steps < 1 or self.n_group < 1 or self.group_size < 2:
            raise ValueError(f"steps={self.steps}, n_group={self.n_group} must be >= 1, "
                             f"group_size={self.group_size} >= 2")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip <= 0:
            raise ValueError(f"lr={self.lr} and grad_clip={self.grad_clip} must be > 0, "
                             f"weight_decay={self.weight_decay} >= 0")
        if not 0.0 <= self.state_weight <= 100.0:
            raise ValueError(f"state_weight={self.state_weight}: must be in [0, 100]")
        if not 0.0 <= self.recon_weight <= 100.0 or not 0.0 <= self.recon_foreground <= 1000.0:
            raise ValueError(f"recon_weight={self.recon_weight} must be in [0, 100], recon_foreground="
                             f"{self.recon_foreground} in [0, 1000]")
        if not 0.0 <= self.state_motion_weight <= 100.0:
            raise ValueError(f"state_motion_weight={self.state_motion_weight}: must be in [0, 100]")
        if not 0.0 <= self.predict_weight <= 100.0 or not 0.0 <= self.sigreg_weight <= 100.0:
            raise ValueError(f"predict_weight={self.predict_weight} and sigreg_weight={self.sigreg_weight} must be "
                             "in [0, 100]")
        if not 0.0 <= self.inverse_weight <= 100.0 or self.inverse_hidden < 1:
            raise ValueError(f"inverse_weight={self.inverse_weight} must be in [0, 100], inverse_hidden="
                             f"{self.inverse_hidden} >= 1")
        if not 0 <= self.mined_negatives <= MAX_COUNT or (self.mined_negatives and self.hard_negatives):
            raise ValueError(f"mined_negatives={self.mined_negatives}: must be in [0, {MAX_COUNT}], and not with "
                             "hard_negatives (one source of extra negatives per run)")
        if not 1 <= self.sigreg_directions <= 4096:
            raise ValueError(f"sigreg_directions={self.sigreg_directions}: must be in [1, 4096]")

    def lr_at(self, step: int) -> float:
        if step < self.warmup:
            return self.lr * (step + 1) / self.warmup
        progress = (step - self.warmup) / max(1, self.steps - self.warmup)
        return self.lr * (self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))
