"""Fitting the keypoint net (cape.keypoints) on a dataset's frames: no label, no state column, no simulator.

Each step draws pairs of frames (t, t') of one training episode, |t' - t| in 1..gap, and a decoder (`Redraw`)
redraws frame t' at half the encoder's side from frame t's appearance and the keypoints of both frames
(Jakab et al. 2018's conditional image generation). The loss is `cape train --recon-foreground`'s weighted
squared error, so the pixels that differ from the average frame (the objects, not the floor) count most.
What moved between t and t' can reach the decoder only through the K points, so they come to sit on the
moving objects' parts. The rest of the model stays frozen and the decoder is dropped after the fit; the
inverse head that reads the points is fitted after (`cape fit-inverse`).

    model, log = fit_keypoints(load_checkpoint("model.safetensors"), [open_dataset("pusht.safetensors")])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from cape.config import COLOUR_CHANNELS, MAX_KEYPOINTS
from cape.data.format import Dataset, joined_episode_ends
from cape.data.split import split_episodes
from cape.errors import CapeInputError
from cape.keypoints import conv_block, gaussian_maps, keypoint_names
from cape.model import CapeModel
from cape.state import dataset_state_names, state_feature_names, state_features
from cape.train.dynamics import DynamicsFitConfig, Transitions, check_sees_objects, fit_rollouts
from cape.train.fine_tune import with_heads
from cape.train.head_fit import check_datasets, optimise_head

__all__ = ["KeypointFitConfig", "Redraw", "fit_keypoint_dynamics", "fit_keypoints", "frame_pairs",
           "head_targets", "keypoint_transitions", "overlap", "point_scale", "with_keypoint_net"]


@dataclass(frozen=True)
class KeypointFitConfig:
    steps: int = 2000
    batch: int = 64  # (source, target) frame pairs per step
    lr: float = 1e-3
    weight_decay: float = 1e-4
    keypoints: int = 8
    width: int = 64  # the keypoint net's channels
    gap: int = 10  # the target frame is 1..gap frames from the source, either way
    foreground: float = 200.0  # as `cape train --recon-foreground`
    sigma: float = 0.1  # width of the Gaussian each keypoint is drawn as, in [-1, 1] image units
    # priors on the points (Zhang et al. 2018), 0 = off: a heatmap's spread (one mode, so the point does not
    # jump between two parts), and the overlap of two points' drawn Gaussians (so they spread over the parts)
    concentration: float = 0.0
    separation: float = 0.0
    prior_ramp: float = 0.5  # the priors' weights rise linearly from 0 over this fraction of the steps
    val_fraction: float = 0.1  # held-out episodes, split as `cape train` splits them
    val_every: int = 250
    val_pairs: int = 256  # fixed validation pairs, drawn once
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "width", "gap", "val_every", "val_pairs"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be a positive integer")
        if not 1 <= self.keypoints <= MAX_KEYPOINTS:
            raise ValueError(f"keypoints={self.keypoints}: must be in [1, {MAX_KEYPOINTS}]")
        if not (self.lr > 0 and self.sigma > 0):
            raise ValueError(f"lr={self.lr} and sigma={self.sigma}: must be > 0")
        for name in ("foreground", "concentration", "separation"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be >= 0")
        if not 0.0 <= self.prior_ramp <= 1.0:
            raise ValueError(f"prior_ramp={self.prior_ramp}: must be in [0, 1]")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction={self.val_fraction}: must be in (0, 1)")


class Redraw(nn.Module):
    """(source (B, 3, S, S) normalised, its keypoints, the target's (B, K, 2)) -> the target (B, C, S/2, S/2):
    the source's appearance at S/4 beside both sets of points drawn as Gaussians, then one doubling."""

    def __init__(self, keypoints: int, sigma: float, channels: int = COLOUR_CHANNELS) -> None:
        super().__init__()
        self.sigma = sigma
        self.appearance = nn.Sequential(*conv_block(3, 32, 2), *conv_block(32, 64, 2))
        self.draw = nn.Sequential(*conv_block(64 + 2 * keypoints, 128, 1), *conv_block(128, 128, 1),
                                  nn.ConvTranspose2d(128, 64, 4, 2, 1), nn.GELU(), nn.Conv2d(64, channels, 3, 1, 1))

    def forward(self, src: torch.Tensor, points_src: torch.Tensor, points_tgt: torch.Tensor) -> torch.Tensor:
        looks = self.appearance(src)  # (B, 64, S/4, S/4)
        side = looks.shape[-1]
        maps = torch.cat([gaussian_maps(points_src, side, self.sigma), gaussian_maps(points_tgt, side, self.sigma)], 1)
        return self.draw(torch.cat([looks, maps], 1))


def frame_pairs(episode_ends: np.ndarray, episodes: tuple[int, ...], rng: np.random.Generator, n: int,
                gap: int) -> tuple[np.ndarray, np.ndarray]:
    """n (source, target) frame rows of `episodes`, the target 1..gap frames before or after the source."""
    ends = np.asarray(episode_ends)
    begins = np.concatenate([[0], ends[:-1]])
    pick = np.asarray(episodes)[rng.integers(0, len(episodes), n)]
    lo, hi = begins[pick], ends[pick]
    src = lo + (rng.random(n) * (hi - lo)).astype(np.int64)
    step = rng.integers(1, gap + 1, n) * rng.choice([-1, 1], n)
    return src, np.clip(src + step, lo, hi - 1)


def with_keypoint_net(model: CapeModel, cfg: KeypointFitConfig) -> CapeModel:
    """A copy of `model` with a new keypoint net and no inverse head (its input widens: refit it after)."""
    config = model.config.replace(keypoints=cfg.keypoints, keypoint_width=cfg.width, inverse_hidden=0)
    return with_heads(model, config, fresh=("keypoints.",)).eval()


def fit_keypoints(model: CapeModel, datasets: Sequence[Dataset],
                  cfg: KeypointFitConfig | None = None) -> tuple[CapeModel, list[dict]]:
    """-> (`model` with a keypoint net fitted on the datasets' frames, the log)."""
    cfg = cfg or KeypointFitConfig()
    frames = _Frames(model, datasets)
    torch.manual_seed(cfg.seed)  # the net's and the decoder's initial weights
    model = with_keypoint_net(model, cfg)
    split = split_episodes(len(frames.episode_ends), cfg.val_fraction, seed=cfg.seed)
    weight = _foreground(frames, split.train, cfg)
    parts = nn.ModuleDict({"net": model.keypoints, "redraw": Redraw(cfg.keypoints, cfg.sigma)})
    val = frame_pairs(frames.episode_ends, split.val, np.random.default_rng(cfg.seed + 1), cfg.val_pairs, cfg.gap)

    def terms(pair: tuple[np.ndarray, np.ndarray]) -> dict[str, torch.Tensor]:
        src, tgt = frames.rows(pair[0]), frames.rows(pair[1])
        (p_src, s_src), (p_tgt, s_tgt) = parts["net"].moments(src), parts["net"].moments(tgt)
        target = F.avg_pool2d(tgt, 2)
        drawn = parts["redraw"](src, p_src, p_tgt)
        return {"redraw": ((drawn - target) ** 2 * weight(target)).mean(),
                "spread": (s_src.mean() + s_tgt.mean()) / 2,
                "overlap": (overlap(p_src, cfg.sigma) + overlap(p_tgt, cfg.sigma)) / 2}

    steps = iter(range(1, cfg.steps + 1))

    def loss(pair: tuple[np.ndarray, np.ndarray]) -> torch.Tensor:
        # a map made sharp before its point has found a part has no gradient left to move it: ramp the priors
        t, ramp = terms(pair), min(1.0, next(steps) / max(1.0, cfg.prior_ramp * cfg.steps))
        return t["redraw"] + ramp * (cfg.concentration * t["spread"] + cfg.separation * t["overlap"])

    @torch.no_grad()
    def validate() -> dict[str, float]:
        parts.eval()
        t = terms(val)  # the redraw error alone picks the kept weights, whatever the priors' weights
        parts.train()
        return {"val_loss": t["redraw"].item(), "val_spread": t["spread"].item(), "val_overlap": t["overlap"].item()}

    log = optimise_head(parts, lambda rng: loss(frame_pairs(frames.episode_ends, split.train, rng, cfg.batch,
                                                            cfg.gap)), validate, cfg)
    return model.eval(), log


def overlap(points: torch.Tensor, sigma: float) -> torch.Tensor:
    """points (B, K, 2) -> the mean over pairs i != j of exp(-|p_i - p_j|^2 / (4 sigma^2)), the overlap of their
    drawn Gaussians of width sigma: 1 where two points coincide, ~0 once they are a few sigma apart."""
    K = points.shape[1]
    if K < 2:
        return points.new_zeros(())
    d2 = torch.cdist(points.float(), points.float()) ** 2  # (B, K, K)
    off = ~torch.eye(K, dtype=torch.bool, device=points.device)
    return torch.exp(-d2 / (4 * sigma**2))[:, off].mean()


def fit_keypoint_dynamics(model: CapeModel, datasets: Sequence[Dataset],
                          cfg: DynamicsFitConfig | None = None) -> tuple[CapeModel, list[dict]]:
    """-> (`model` with a keypoint dynamics head fitted on its keypoint net's points of the datasets' frames and
    their actions, the log): how the points move under an action, for the "keypoints" cost space."""
    cfg = cfg or DynamicsFitConfig()
    if cfg.frame not in (None, "residual"):
        raise CapeInputError(f"--frame {cfg.frame}: the keypoints are no named state, so their head sees them in "
                             "the residual frame", "frame")
    data = keypoint_transitions(model, datasets, with_state=cfg.with_state)
    if not cfg.allow_robot_state:
        check_sees_objects(data)  # points on the robot alone would plan the straight line
    torch.manual_seed(cfg.seed)
    config = model.config.replace(keypoint_dynamics_hidden=cfg.hidden, keypoint_dynamics_layers=cfg.layers,
                                  keypoint_with_state=cfg.with_state)
    model = with_heads(model, config, fresh=("keypoint_dynamics.",)).eval()
    return model, fit_rollouts(model.keypoint_dynamics, data, cfg, partial(point_scale, points=2 * config.keypoints))


def point_scale(state: torch.Tensor, points: int) -> torch.Tensor:
    """The units of the keypoint dynamics loss, (S,) from the training states (M, S): one for every point
    coordinate, the RMS of their stds, as the keypoints space counts them alike (each its own std would make
    the jitter of a point that sits still on the fixed scene, std ~0.01, weigh 70x a moving one's error); the
    state columns after them (`with_state`) in their own std."""
    std = state.std(0).clamp(min=1e-6)
    return torch.cat([std[:points].pow(2).mean().sqrt().expand(points), std[points:]])


@torch.no_grad()
def keypoint_transitions(model: CapeModel, datasets: Sequence[Dataset], batch: int = 1000,
                         with_state: bool = False) -> Transitions:
    """The model's keypoints of every frame (M, 2K), as the state of `cape.train.dynamics`' transitions; with
    `with_state`, then the datasets' state as the model's state head predicts it (standardised features)."""
    if not model.config.keypoints:
        raise CapeInputError("this model has no keypoint net: fit one with `cape fit-keypoints`", "checkpoint")
    check_datasets(model, datasets)
    model.eval()
    points = [model.keypoints(model.preprocess(torch.from_numpy(ds.frame_rows(i, i + batch)))).flatten(1).float()
              for ds in datasets for i in range(0, ds.num_frames, batch)]
    state, names = torch.cat(points), keypoint_names(model.config.keypoints)
    if with_state:
        state, names = torch.cat([state, head_targets(model, datasets)], 1), names + model.config.state_features
    actions = torch.tensor(np.concatenate([d.actions for d in datasets]), dtype=torch.float32)
    return Transitions(state, actions, joined_episode_ends(list(datasets)), names, None)


def head_targets(model: CapeModel, datasets: Sequence[Dataset]) -> torch.Tensor:
    """The datasets' state as the model's state head is trained to read it: standardised features (M, F)."""
    if not model.config.state_features:
        raise CapeInputError("--with-state needs a model with a state head: train it with `cape train "
                             "--state-weight W` on data with a state column", "with_state")
    rows = []
    for ds in datasets:
        if ds.state is None:
            raise CapeInputError(f"{ds.path} has no state column for --with-state", "data")
        names = dataset_state_names(ds.meta.info, ds.state.shape[1])
        generator = ds.meta.info.get("generator")
        if state_feature_names(names, generator) != model.config.state_features:
            raise CapeInputError(f"{ds.path}'s state {list(names)} gives other features than the model's state "
                                 f"head reads ({list(model.config.state_features)})", "data")
        rows.append(state_features(ds.state, names, generator))
    raw = torch.from_numpy(np.concatenate(rows))
    return (raw - model.state_mean.float()) / model.state_std.float()


class _Frames:
    """The datasets' frames end to end, read lazily and preprocessed by the model as it sees them."""

    def __init__(self, model: CapeModel, datasets: Sequence[Dataset]) -> None:
        if not datasets:
            raise CapeInputError("no dataset given", "data")
        self.model, self.datasets = model, list(datasets)
        self.offsets = np.cumsum([0] + [d.num_frames for d in datasets])
        self.episode_ends = joined_episode_ends(self.datasets)

    @torch.no_grad()
    def rows(self, index: np.ndarray) -> torch.Tensor:
        """Frame rows (n,) -> (n, 3, S, S) in the encoder's normalised pixels, fp32."""
        which = np.searchsorted(self.offsets, index, side="right") - 1
        raw = [self.datasets[d].frame_rows(r - self.offsets[d], r - self.offsets[d] + 1)
               for d, r in zip(which, index, strict=True)]
        return self.model.preprocess(torch.from_numpy(np.concatenate(raw))).float()


def _foreground(frames: _Frames, episodes: tuple[int, ...], cfg: KeypointFitConfig):
    """The loss's pixel weight for a target (n, 3, s, s): 1 + foreground x its distance from the average
    training frame (in [0, 1] pixels), as `cape train --recon-foreground`."""
    sample = frame_pairs(frames.episode_ends, episodes, np.random.default_rng(cfg.seed + 2), 1024, 1)[0]
    mean = torch.cat([F.avg_pool2d(frames.rows(sample[i:i + 256]), 2) for i in range(0, len(sample), 256)]).mean(0)
    scale = float(frames.model.pixel_std.mean())  # normalised pixels -> [0, 1] ones

    def weight(target: torch.Tensor) -> torch.Tensor:
        return 1 + cfg.foreground * scale * (target - mean).abs().mean(1, keepdim=True)

    return weight
