"""Exact-resume training state: optimizer moments and the step, as safetensors + JSON (no pickle).

The model and its training state are two files, committed as a pair (issue 12: renaming them one after the
other let a kill -9 leave the model a step ahead of the optimizer). `save_pair` writes the model under a
step-stamped pending name, then the training state (which records the model's weights sha256): that one
rename is the commit. Only then does the pending model replace the model file. `check_resume` finishes a
save that was killed after its commit, drops one killed before it, and refuses a pair that disagrees.
"""

from __future__ import annotations

import glob
import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from cape.atomic import remove_stale_temps, save_safetensors_atomic
from cape.checkpoint import read_checkpoint_header, save_checkpoint
from cape.errors import CheckpointError
from cape.model import CapeModel

TRAIN_STATE = "train_state.safetensors"


def pending_model(model_path: Path, step: int) -> Path:
    """Where the step-`step` model waits for its training state: model.step-120.safetensors."""
    return model_path.with_name(f"{model_path.stem}.step-{step}{model_path.suffix}")


def remove_pending_models(model_path: Path) -> None:
    """Delete the models of saves killed before their commit, and the temp files of those killed mid-write."""
    pattern = _pending_glob(model_path)
    for path in model_path.parent.glob(pattern):
        path.unlink(missing_ok=True)
    remove_stale_temps(model_path.parent, pattern)


def pending_models(model_path: Path) -> list[Path]:
    return sorted(model_path.parent.glob(_pending_glob(model_path)))


def _pending_glob(model_path: Path) -> str:
    return f"{glob.escape(model_path.stem)}.step-*{glob.escape(model_path.suffix)}"


def save_pair(model: CapeModel, model_path: Path, state_path: Path, optimizer: torch.optim.Optimizer, step: int,
              history: list[dict], metadata: dict[str, Any]) -> None:
    """Write the model and its training state so that a kill at any moment leaves a consistent pair."""
    pending = save_checkpoint(model, pending_model(model_path, step), metadata={**metadata, "step": step})
    digest = read_checkpoint_header(pending)["weights_sha256"]
    save_train_state(state_path, optimizer, step, history, model_sha256=digest)  # the commit
    pending.replace(model_path)


def save_train_state(path: Path, optimizer: torch.optim.Optimizer, step: int, history: list[dict],
                     model_sha256: str | None = None) -> None:
    """Atomically write the optimizer state and training history; `model_sha256`: the weights it goes with."""
    sd = optimizer.state_dict()
    tensors = {f"state.{i}.{k}": v.detach().cpu().contiguous()
               for i, st in sd["state"].items() for k, v in st.items() if isinstance(v, torch.Tensor)}
    meta = {"step": str(step), "param_groups": json.dumps(sd["param_groups"]), "history": json.dumps(history)}
    if model_sha256 is not None:
        meta["model_weights_sha256"] = model_sha256
    save_safetensors_atomic(tensors, path, meta)


def read_train_state_meta(path: Path) -> dict[str, str]:
    """The training state's header (step, model_weights_sha256, history...), reading no tensors."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        int(meta["step"])
    except Exception as exc:  # safetensors raises several types for damaged files
        raise CheckpointError(f"training state {path} is unreadable: {exc!r}") from exc
    return meta


def load_train_state(path: Path, optimizer: torch.optim.Optimizer) -> tuple[int, list[dict]]:
    """Restore the optimizer in place; returns (step, history)."""
    meta = read_train_state_meta(path)
    try:
        tensors = load_file(str(path))
    except Exception as exc:  # safetensors raises several types for damaged files
        raise CheckpointError(f"training state {path} is unreadable: {exc}") from exc
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, t in tensors.items():
        _, idx, key = name.split(".", 2)
        state.setdefault(int(idx), {})[key] = t
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return int(meta["step"]), json.loads(meta["history"])


def check_resume(model_path: Path, state_path: Path) -> int | None:
    """Make `model_path` the model that `state_path` was saved with; returns their step (None: nothing saved).

    Finishes a save killed between its commit and the model's rename, deletes pending models and temp files
    of saves killed before their commit, and raises CheckpointError (with the fix) when the pair disagrees.
    Call it only while no other process writes the run."""
    for path in (model_path, state_path):
        remove_stale_temps(path.parent, glob.escape(path.name))
    if not state_path.exists():
        _no_state(model_path, state_path)
        return None
    meta = read_train_state_meta(state_path)
    step = int(meta["step"])
    pending = pending_model(model_path, step)
    if not _pairs(model_path, meta) and _pairs(pending, meta):
        pending.replace(model_path)  # the save was committed: finish it
    if not _pairs(model_path, meta):
        raise CheckpointError(_disagreement(model_path, state_path, step))
    remove_pending_models(model_path)  # saves killed before their commit
    return step


def _no_state(model_path: Path, state_path: Path) -> None:
    """A model without its training state cannot be resumed exactly (no optimizer moments, no step)."""
    remove_pending_models(model_path)  # a first save killed before its commit
    if model_path.exists():
        raise CheckpointError(f"--resume: {model_path.parent} holds {model_path.name} but no {state_path.name}, so "
                              f"its optimizer state and step are lost (fix: --init {model_path} to train on from "
                              "its weights with a fresh optimizer, or --overwrite to start again)")


def _pairs(model_path: Path, state_meta: dict[str, str]) -> bool:
    """Whether `model_path` holds the weights the training state was saved with (by sha256, else by step)."""
    if not model_path.is_file():
        return False
    header = read_checkpoint_header(model_path)
    if "model_weights_sha256" in state_meta:
        return header.get("weights_sha256") == state_meta["model_weights_sha256"]
    return _model_step(header) == int(state_meta["step"])  # a state written before the pair was recorded


def _model_step(header: dict[str, str]) -> int | None:
    try:
        return int(json.loads(header.get("metadata", "{}"))["step"])
    except (KeyError, TypeError, ValueError):
        return None


def _disagreement(model_path: Path, state_path: Path, step: int) -> str:
    model_step = _model_step(read_checkpoint_header(model_path)) if model_path.is_file() else None
    has = f"a model of step {model_step}" if model_path.is_file() else "no model"
    return (f"--resume: {state_path.name} is the optimizer state of step {step}, but {model_path.parent} holds "
            f"{has} that is not the one it was saved with (the two were written apart, e.g. by an older CAPE "
            f"killed mid-save; fix: --init {model_path} to train on from the model with a fresh optimizer, or "
            "--overwrite to start again)")
