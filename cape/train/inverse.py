"""Fitting the inverse dynamics head (cape.inverse) on a model's own state tokens: frames and actions only.

The model is frozen. Every frame of the datasets is encoded once into its state token (the empty-action
query); the head then learns, for every start row t of a training episode and every h in 1..H with t + h in
the episode, the recorded actions a_t .. a_{t+h-1} from (z_t, z_{t+h}, h), with a squared error in normalised
units over those h actions (`cape.loss.inverse_loss`). Validation: held-out episodes (the trainer's split).
Encoding PushT's 82,000 frames takes ~2.5 min at 2 threads, a 6,000-step fit ~1.5 min.

    model, log = fit_inverse(load_checkpoint("model.safetensors"), [open_dataset("pusht.safetensors")])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cape.config import CapeConfig
from cape.data.format import Dataset, joined_episode_ends
from cape.data.split import split_episodes
from cape.errors import CapeInputError
from cape.loss import inverse_loss
from cape.model import CapeModel
from cape.progress import progress_bar
from cape.train.dynamics import rollout_windows
from cape.train.fine_tune import with_heads
from cape.train.head_fit import check_datasets, fit_summary, optimise_head

__all__ = ["InverseFitConfig", "Tokens", "branch_pairs", "encode_tokens", "fit_inverse", "fit_summary",
           "goal_windows", "with_inverse_head"]


@dataclass(frozen=True)
class InverseFitConfig:
    steps: int = 6000
    batch: int = 512  # (start, goal) pairs per step
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 512
    layers: int = CapeConfig.inverse_layers
    val_fraction: float = 0.1  # held-out episodes, split as `cape train` splits them
    val_every: int = 500
    val_pairs: int = 8000  # fixed validation pairs, drawn once
    encode_batch: int = 500  # frames per encoder forward
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "hidden", "layers", "val_every", "val_pairs", "encode_batch"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be a positive integer")
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr}: must be > 0")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction={self.val_fraction}: must be in (0, 1)")


@dataclass(frozen=True)
class Tokens:
    """The state tokens of one or more datasets' frames, end to end, with their actions."""

    z: torch.Tensor  # (M, plan_state_dim) fp32: the state token, then the keypoints (`CapeModel.plan_state`)
    actions: torch.Tensor  # (M, A) normalised: row t leads from frame t to t + 1 (an episode's last: padding)
    episode_ends: np.ndarray  # (E,)


@torch.no_grad()
def encode_tokens(model: CapeModel, datasets: Sequence[Dataset], batch: int = 500) -> Tokens:
    """Every frame's plan state (the frozen model's state token and keypoints), and the normalised actions."""
    check_datasets(model, datasets)
    model.eval()
    zs: list[torch.Tensor] = []
    total = sum(ds.num_frames for ds in datasets)
    with progress_bar(total=total, desc="encode", unit="frame") as bar:
        for ds in datasets:
            for i in range(0, ds.num_frames, batch):
                frames = torch.from_numpy(ds.frame_rows(i, i + batch))
                zs.append(model.plan_state(model.context(frames)).float())
                bar.update(len(frames))
    actions = torch.tensor(np.concatenate([ds.actions for ds in datasets]), dtype=torch.float32)
    return Tokens(torch.cat(zs), model.normalize_actions(actions).float(), joined_episode_ends(list(datasets)))


def goal_windows(episode_ends: np.ndarray, episodes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Start rows t of `episodes` that have a later frame, and each one's episode end row (exclusive)."""
    starts = rollout_windows(episode_ends, episodes, 1)
    return starts, np.asarray(episode_ends)[np.searchsorted(episode_ends, starts, side="right")]


def with_inverse_head(model: CapeModel, cfg: InverseFitConfig) -> CapeModel:
    """A copy of `model` with a new, unfitted inverse head (its other weights kept)."""
    config = model.config.replace(inverse_hidden=cfg.hidden, inverse_layers=cfg.layers)
    return with_heads(model, config, fresh=("inverse.",)).eval()  # a refit starts from a new head


def fit_inverse(model: CapeModel, datasets: Sequence[Dataset],
                cfg: InverseFitConfig | None = None) -> tuple[CapeModel, list[dict]]:
    """-> (`model` with an inverse head fitted on its own state tokens of the datasets' frames, the log)."""
    cfg = cfg or InverseFitConfig()
    data = encode_tokens(model, datasets, cfg.encode_batch)
    torch.manual_seed(cfg.seed)  # the new head's initial weights: the same fit gives the same head
    model = with_inverse_head(model, cfg)
    split = split_episodes(len(data.episode_ends), cfg.val_fraction, seed=cfg.seed)
    train, val = goal_windows(data.episode_ends, split.train), goal_windows(data.episode_ends, split.val)
    if not len(train[0]) or not len(val[0]):
        raise CapeInputError("episodes need at least 2 frames each for the inverse head", "data")
    val_batch = _pairs(data, val, np.random.default_rng(cfg.seed + 1), cfg.val_pairs, model.config.horizon)
    return model, _optimise(model, data, train, val_batch, cfg)


def _pairs(data: Tokens, windows: tuple[np.ndarray, np.ndarray], rng: np.random.Generator, n: int,
           horizon: int) -> tuple[torch.Tensor, ...]:
    """n random (z_t, z_{t+h}, h, actions (n, H, A)) with h uniform in 1..min(H, frames left)."""
    starts, ends = windows
    pick = rng.integers(0, len(starts), n)
    t, left = starts[pick], ends[pick] - 1 - starts[pick]
    h = 1 + (rng.random(n) * np.minimum(horizon, left)).astype(np.int64)
    rows = torch.as_tensor(t)[:, None] + torch.arange(horizon)  # rows past h: masked by the loss
    rows = rows.clamp(max=len(data.actions) - 1)
    return data.z[t], data.z[t + h], torch.as_tensor(h), data.actions[rows]


def _optimise(model: CapeModel, data: Tokens, train: tuple[np.ndarray, np.ndarray],
              val: tuple[torch.Tensor, ...], cfg: InverseFitConfig) -> list[dict]:
    head, horizon = model.inverse, model.config.horizon

    def batch_loss(rng: np.random.Generator) -> torch.Tensor:
        z, goal, h, target = _pairs(data, train, rng, cfg.batch, horizon)
        return inverse_loss(head(z, goal, h), target, h)

    return optimise_head(head, batch_loss, lambda: _validate(model, val), cfg)


@torch.no_grad()
def _validate(model: CapeModel, val: tuple[torch.Tensor, ...]) -> dict[str, float]:
    """Validation loss, and the median distance between proposed and recorded actions in raw units."""
    z, goal, h, target = val
    model.inverse.eval()
    pred = model.inverse(z, goal, h)
    loss = inverse_loss(pred, target, h).item()
    keep = torch.arange(pred.shape[1])[None] < h[:, None]
    err = (model.denormalize_actions(pred) - model.denormalize_actions(target)).norm(dim=-1)[keep]
    model.inverse.train()
    return {"val_loss": loss, "val_action_error": float(err.median())}


def branch_pairs(state: torch.Tensor, actions: torch.Tensor,
                 offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The trainer's end-to-end inverse pairs (`cape train --inverse-weight`): each goal-convergent sample's
    two branches start at offsets k1 != k2 of one window, so the earlier branch's state token, the later one's
    and the earlier branch's first |k2 - k1| actions are an inverse pair, at no extra encoder cost.

    state: (2B, d) branch-major state tokens; actions: (2, B, H, A) each branch's actions from its own frame,
    left-aligned; offsets: (2, B) -> (z (M, d), goal (M, d), steps (M,), actions (M, H, A)) over the M samples
    whose branches differ."""
    offsets = offsets.to(state.device)
    B = offsets.shape[1]
    early = (offsets[1] < offsets[0]).long()  # (B,) which branch starts first
    late, rows = 1 - early, torch.arange(B, device=state.device)
    steps = offsets[late, rows] - offsets[early, rows]  # (B,) >= 0
    keep = steps > 0
    return (state[early * B + rows][keep], state[late * B + rows][keep], steps[keep],
            actions[early, rows][keep])
