"""Exact-resume training state: optimizer moments and the step, as safetensors + JSON (no pickle)."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file

from cape.atomic import save_safetensors_atomic
from cape.errors import CheckpointError

TRAIN_STATE = "train_state.safetensors"


def save_train_state(path: Path, optimizer: torch.optim.Optimizer, step: int, history: list[dict]) -> None:
    """Atomically write the optimizer state and training history next to the model checkpoint."""
    sd = optimizer.state_dict()
    tensors = {f"state.{i}.{k}": v.detach().cpu().contiguous()
               for i, st in sd["state"].items() for k, v in st.items() if isinstance(v, torch.Tensor)}
    meta = {"step": str(step), "param_groups": json.dumps(sd["param_groups"]), "history": json.dumps(history)}
    save_safetensors_atomic(tensors, path, meta)


def load_train_state(path: Path, optimizer: torch.optim.Optimizer) -> tuple[int, list[dict]]:
    """Restore the optimizer in place; returns (step, history)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata()
        tensors = load_file(str(path))
    except Exception as exc:  # safetensors raises several types for damaged files
        raise CheckpointError(f"training state {path} is unreadable: {exc}") from exc
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, t in tensors.items():
        _, idx, key = name.split(".", 2)
        state.setdefault(int(idx), {})[key] = t
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return int(meta["step"]), json.loads(meta["history"])
