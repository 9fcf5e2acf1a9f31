"""Fitting the state dynamics head (cape.dynamics) on a dataset's state and action columns: no images.

The head learns s_{t+1} = f(s_t, a_t) from every transition of the training episodes, trained on
`horizon`-step rollouts of its own predictions (errors compound when CEM rolls it out, so they are what it
is taught to keep small), and validated on held-out episodes (the trainer's split). A PushT fit of 6,000
steps takes ~5 min on one CPU core.

    model = load_checkpoint("checkpoints/pusht_block_pose.safetensors")      # a model with a state head
    model, log = fit_dynamics(model, [open_dataset("pusht.safetensors")])    # data with its state column
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cape.data.format import Dataset, joined_episode_ends
from cape.data.robot_state import action_explained
from cape.data.split import split_episodes
from cape.dynamics import StateDynamics, frame_for
from cape.errors import CapeInputError
from cape.loss import dynamics_loss
from cape.model import CapeModel
from cape.state import dataset_state_names, state_from_features
from cape.train.fine_tune import with_heads
from cape.train.head_fit import fit_summary, optimise_head

__all__ = ["DynamicsFitConfig", "Transitions", "check_sees_objects", "fit_dynamics", "fit_rollouts", "fit_summary",
           "rollout_windows", "transitions", "with_dynamics_head"]


@dataclass(frozen=True)
class DynamicsFitConfig:
    steps: int = 6000
    batch: int = 512  # windows per step
    horizon: int = 5  # steps of each training rollout
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 256
    layers: int = 3
    frame: str | None = None  # None: the one registered for the data's generator (cape.dynamics.frame_for)
    val_fraction: float = 0.1  # held-out episodes, split as `cape train` splits them
    val_every: int = 500
    seed: int = 0
    # fit over a state that is the robot's own (cape.data.robot_state) all the same: it plans the straight line
    allow_robot_state: bool = False
    # keypoint heads only (`fit_keypoint_dynamics`): roll the state head's features out beside the points
    with_state: bool = False

    def __post_init__(self) -> None:
        for name in ("steps", "batch", "horizon", "hidden", "layers", "val_every"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be a positive integer")
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr}: must be > 0")


def rollout_windows(episode_ends: np.ndarray, episodes: tuple[int, ...], horizon: int) -> np.ndarray:
    """Start rows t of the `horizon`-step windows (t .. t + horizon all inside one of `episodes`)."""
    starts = []
    for i in episodes:
        begin = int(episode_ends[i - 1]) if i else 0
        starts.append(np.arange(begin, int(episode_ends[i]) - horizon))
    return np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)


def with_dynamics_head(model: CapeModel, state_names: tuple[str, ...], cfg: DynamicsFitConfig,
                       generator: str | None) -> CapeModel:
    """A copy of `model` with a new, unfitted dynamics head over `state_names` (its other weights kept)."""
    if not model.config.state_features:
        raise CapeInputError("fit-dynamics plans from the states the state head reads: this checkpoint has no state "
                             "head (train one with `cape train --state-weight W`)", "checkpoint")
    state_from_features(torch.zeros(len(model.config.state_features)), model.config.state_features, state_names)
    config = model.config.replace(dynamics_frame=cfg.frame or frame_for(generator), dynamics_state=state_names,
                                  dynamics_hidden=cfg.hidden, dynamics_layers=cfg.layers)
    return with_heads(model, config, fresh=("dynamics.",)).eval()  # a refit starts from a new head


@dataclass(frozen=True)
class Transitions:
    """The state and action columns of one or more datasets, end to end."""

    state: torch.Tensor  # (M, S)
    actions: torch.Tensor  # (M, A): row t leads from state t to t + 1 (an episode's last row is padding)
    episode_ends: np.ndarray  # (E,)
    names: tuple[str, ...]  # the state's dimension names
    generator: str | None


def transitions(datasets: Sequence[Dataset]) -> Transitions:
    """Concatenate datasets whose states share their names (CapeInputError naming the one that differs)."""
    parts, names = [], None
    for ds in datasets:
        if ds.state is None:
            raise CapeInputError(f"{ds.path} has no state column: the dynamics head is fitted on states", "data")
        these = dataset_state_names(ds.meta.info, ds.state.shape[1])
        if names is not None and these != names:
            raise CapeInputError(f"{ds.path} has state {list(these)}, the first dataset {list(names)}", "data")
        names = these
        parts.append(ds)
    if not parts:
        raise CapeInputError("no dataset given", "data")
    return Transitions(torch.tensor(np.concatenate([d.state for d in parts]), dtype=torch.float32),
                       torch.tensor(np.concatenate([d.actions for d in parts]), dtype=torch.float32),
                       joined_episode_ends(parts), names, parts[0].meta.info.get("generator"))


def check_sees_objects(data: Transitions) -> None:
    """CapeInputError when the state is the robot's own (every dimension's step linear in the action)."""
    explained = action_explained(data.state.numpy(), data.actions.numpy(), data.episode_ends, data.names)
    if explained.robot_only:
        raise CapeInputError(
            f"the state {list(data.names)} is the robot's own: a linear map of the action explains each step "
            f"(R² {explained.describe()}), so no object is in it. A dynamics head over it plans the robot "
            "straight to where the goal frame has it, whatever the objects do. Plan from pixels instead (the "
            "model's latent space; `cape train --recon-weight W` teaches its tokens the objects), or pass "
            "--allow-robot-state to fit it anyway", "data")


def fit_dynamics(model: CapeModel, datasets: Sequence[Dataset],
                 cfg: DynamicsFitConfig | None = None) -> tuple[CapeModel, list[dict]]:
    """-> (`model` with a dynamics head fitted on the datasets' states, the log: one row per validation)."""
    cfg = cfg or DynamicsFitConfig()
    if cfg.with_state:
        raise CapeInputError("--with-state adds the state head's features to a keypoint dynamics head: pass it "
                             "with --keypoints", "with_state")
    data = transitions(datasets)
    if not cfg.allow_robot_state:
        check_sees_objects(data)
    torch.manual_seed(cfg.seed)  # the new head's initial weights: the same fit gives the same head
    model = with_dynamics_head(model, data.names, cfg, data.generator)
    return model, fit_rollouts(model.dynamics, data, cfg)


def fit_rollouts(head: StateDynamics, data: Transitions, cfg: DynamicsFitConfig,
                 scale: Callable[[torch.Tensor], torch.Tensor] | None = None) -> list[dict]:
    """Fit `head` in place on `cfg.horizon`-step rollouts of the training episodes' transitions -> the log.
    `scale`: the training states (M, S) -> the (S,) units the loss counts each dimension's error in (default:
    its std)."""
    split = split_episodes(len(data.episode_ends), cfg.val_fraction, seed=cfg.seed)
    train = rollout_windows(data.episode_ends, split.train, cfg.horizon)
    val = rollout_windows(data.episode_ends, split.val, cfg.horizon)
    if not len(train) or not len(val):
        raise CapeInputError(f"episodes too short for {cfg.horizon}-step windows (--horizon)", "data")
    one = rollout_windows(data.episode_ends, split.train, 1)
    head.set_stats(data.state[one], data.actions[one], data.state[one + 1])
    if scale is not None:
        head.scale.copy_(scale(data.state[one]))
    return _optimise(head, data.state, data.actions, train, val, cfg)


def _optimise(head: torch.nn.Module, state: torch.Tensor, actions: torch.Tensor, train: np.ndarray,
              val: np.ndarray, cfg: DynamicsFitConfig) -> list[dict]:
    torch.manual_seed(cfg.seed)

    def batch_loss(rng: np.random.Generator) -> torch.Tensor:
        return _window_loss(head, state, actions, train[rng.integers(0, len(train), cfg.batch)], cfg.horizon)

    return optimise_head(head, batch_loss, lambda: _validate(head, state, actions, val, cfg.horizon), cfg)


def _rollout(head: torch.nn.Module, state: torch.Tensor, actions: torch.Tensor, starts: np.ndarray,
             horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The head rolled out over the windows from `starts` -> (predicted, true) states after each action (B, H, S)."""
    idx = torch.as_tensor(starts)[:, None] + torch.arange(horizon + 1)  # (B, H + 1) rows
    return head.rollout(state[idx[:, 0]], actions[idx[:, :-1]][:, None])[:, 0], state[idx[:, 1:]]


def _window_loss(head: torch.nn.Module, state: torch.Tensor, actions: torch.Tensor, starts: np.ndarray,
                 horizon: int) -> torch.Tensor:
    return dynamics_loss(head, *_rollout(head, state, actions, starts, horizon))


@torch.no_grad()
def _validate(head: torch.nn.Module, state: torch.Tensor, actions: torch.Tensor, val: np.ndarray,
              horizon: int) -> dict[str, float]:
    """Validation loss, and the median |error| of each state dimension after the last step, in the frame's
    units (PushT: of the success test's tolerances, 20 px and pi/9)."""
    head.eval()
    pred, true = _rollout(head, state, actions, val, horizon)
    loss = dynamics_loss(head, pred, true).item()
    err = head.errors(pred[:, -1], true[:, -1]).abs().median(0).values
    head.train()
    return {"val_loss": loss, **{f"val_error_{n}": float(e) for n, e in zip(head.state_names, err, strict=True)}}
