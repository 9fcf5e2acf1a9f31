"""Where a training run starts: its starting point (resume, --init, scratch) and the config its data asks for."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from cape.config import CapeConfig
from cape.data.format import Dataset
from cape.data.robot_state import action_explained
from cape.train.run_folder import MODEL_FILE

__all__ = ["StartingPoint", "fit_config_to_data", "head_changes", "resolve_start", "robot_state_note"]


@dataclass(frozen=True)
class StartingPoint:
    """Where a run's weights come from, and why that source won (`resolve_start`)."""

    source: Literal["resume", "init", "scratch"]
    path: Path | None  # the checkpoint loaded; None from scratch
    reason: str  # one line for the log


def resolve_start(out: Path, resume: bool, init: str | Path | None) -> StartingPoint:
    """The precedence of a run's starting point, in one place.

    1. `resume` with a checkpoint in `out`: continue that run (its weights, optimizer and step). An `init`
       is not reloaded: the run already holds what it learned from it.
    2. `init`: fine-tune from that checkpoint (its config and action statistics; the preset is ignored).
    3. Neither: a new model of the preset, random weights (its encoder pretrained unless `pretrained=False`,
       which applies to every source: a checkpoint without its frozen encoder loads it the same way).
    Call it after `check_resume` has finished or dropped an interrupted save in `out`.
    """
    saved = out / MODEL_FILE
    nothing = f" (--resume: no checkpoint in {out} yet)" if resume else ""
    if resume and saved.exists():
        kept = f"; --init {init} is where it started, not reloaded" if init is not None else ""
        return StartingPoint("resume", saved, f"resuming the run in {out}{kept}")
    if init is not None:
        return StartingPoint("init", Path(init), f"fine-tuning from --init {init}{nothing}")
    return StartingPoint("scratch", None, f"a new model from the preset{nothing}")


def robot_state_note(ds: Dataset, names: tuple[str, ...]) -> str | None:
    """A note for a state head over the robot's own state: a fine auxiliary, but it sees no object."""
    explained = action_explained(np.asarray(ds.state), np.asarray(ds.actions), ds.episode_ends, names)
    if not explained.robot_only:
        return None
    return (f"note: the state {list(names)} is the robot's own (each step linear in the action: R² "
            f"{explained.describe()}); the state head learns the robot, not the objects, and `cape fit-dynamics` "
            "refuses it: plan in the latent space (--recon-weight teaches the tokens the objects)")


def fit_config_to_data(model_cfg: CapeConfig, ds: Dataset, state_names: tuple[str, ...] | None,
                       recon_size: int = 0, recon_patches: bool = False,
                       inverse_hidden: int = 0, recon_orient: bool = False) -> tuple[CapeConfig, list[str]]:
    """A model's config with the data's action space (and the heads the objective trains: the state head's
    features, the frame decoder's size): the preset's are placeholders. Returns the config and one note per
    field changed, for the log."""
    notes, fields = [], {}
    if (model_cfg.action_dim, model_cfg.action_names) != (ds.action_dim, ds.meta.action_names):
        notes.append(f"preset {model_cfg.name}: actions {list(model_cfg.action_names)} -> the data's "
                     f"{list(ds.meta.action_names)}")
        fields.update(action_dim=ds.action_dim, action_names=ds.meta.action_names)
    heads, head_notes = head_changes(model_cfg, state_names, recon_size, recon_patches, inverse_hidden, recon_orient)
    fields.update(heads)
    notes += head_notes
    return (model_cfg.replace(**fields) if fields else model_cfg), notes


def head_changes(model_cfg: CapeConfig, state_names: tuple[str, ...] | None, recon_size: int = 0,
                 recon_patches: bool = False, inverse_hidden: int = 0,
                 recon_orient: bool = False) -> tuple[dict[str, object], list[str]]:
    """The config fields a run's objective needs of its heads that `model_cfg` lacks, and a note for each."""
    notes, fields = [], {}
    if state_names is not None and tuple(model_cfg.state_features) != tuple(state_names):
        notes.append(f"state head on the data's {len(state_names)} features (--state-weight)")
        fields["state_features"] = state_names
    if recon_size and model_cfg.recon_size != recon_size:
        notes.append(f"frame decoder redrawing {recon_size} px frames (--recon-weight)")
        fields["recon_size"] = recon_size
    if recon_size and recon_patches and not model_cfg.recon_patches:
        notes.append("patch decoder: each context token redraws its patch (--recon-patches)")
        fields["recon_patches"] = True
    if recon_size and recon_orient and not model_cfg.recon_orient:
        notes.append("frame decoder also redraws the frames' oriented-gradient maps (--recon-orient)")
        fields["recon_orient"] = True
    if inverse_hidden and not model_cfg.inverse_hidden:
        notes.append(f"inverse dynamics head, {inverse_hidden} wide (--inverse-weight)")
        fields["inverse_hidden"] = inverse_hidden
    return fields, notes
