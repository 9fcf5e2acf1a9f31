"""Checkpoints: one safetensors file, its JSON header holding config, action statistics and metadata.

Loading parses JSON and raw tensors only (no pickle, no code runs). Writes are atomic (temp file + rename).
A frozen pretrained encoder is not stored (it is loaded from its source) unless `include_frozen_encoder`.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open

from cape.atomic import save_safetensors_atomic
from cape.config import CapeConfig
from cape.contract import ActionContract
from cape.errors import CheckpointError
from cape.model import CapeModel

FORMAT = "cape-checkpoint"
FORMAT_VERSION = 1
_MAX_HEADER = 100 * 1024 * 1024


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path
    sha256: str  # of the whole file, as /v1/info reports it
    format_version: int
    metadata: dict[str, Any] = field(default_factory=dict)  # training metadata (steps, data, figures...)


def save_checkpoint(model: CapeModel, path: str | Path, *, metadata: dict[str, Any] | None = None,
                    include_frozen_encoder: bool = False) -> Path:
    """Write `model` to `path` atomically; returns the path."""
    path = Path(path)
    tensors = _tensors_to_save(model, include_frozen_encoder)
    header = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "config": json.dumps(model.config.to_dict()),
        "action_mean": json.dumps(model.action_mean.tolist()),
        "action_std": json.dumps(model.action_std.tolist()),
        "weights_sha256": _weights_digest(tensors),
        "metadata": json.dumps(metadata or {}, default=str),
    }
    if model.action_contract is not None:
        header["action_contract"] = json.dumps(model.action_contract.to_dict())
    save_safetensors_atomic(tensors, path, header)
    return path


def load_checkpoint(path: str | Path, *, device: str | torch.device = "cpu",
                    pretrained_encoder: bool = True) -> CapeModel:
    """Read a checkpoint written by `save_checkpoint`; the model comes back in eval mode.

    `model.checkpoint_info` then holds the file's sha256, format version and training metadata.
    """
    path = Path(path)
    header = _read_header(path)
    meta = _check_format(path, header.get("__metadata__", {}))
    try:
        config = CapeConfig.from_dict(json.loads(meta["config"]))
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: the stored config is invalid: {exc}") from exc
    tensors = _read_tensors(path)
    if _weights_digest(tensors) != meta.get("weights_sha256"):
        raise CheckpointError(f"{path}: weights do not match their stored sha256 (the file is corrupt)")
    has_encoder = any(k.startswith("encoder.") for k in tensors)
    model = CapeModel(config, pretrained=pretrained_encoder and not has_encoder)
    _load_state(model, tensors, path, has_encoder)
    model.set_action_contract(_read_contract(meta, path, config.action_dim))
    model.checkpoint_info = CheckpointInfo(path, file_sha256(path), int(meta["format_version"]),
                                           json.loads(meta.get("metadata", "{}")))
    return model.to(device).eval()


def _read_contract(meta: dict[str, str], path: Path, action_dim: int) -> ActionContract | None:
    """Checkpoints written before the contract was recorded have none."""
    if "action_contract" not in meta:
        return None
    try:
        contract = ActionContract.from_dict(json.loads(meta["action_contract"]))
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: the stored action contract is invalid: {exc!r}") from exc
    if len(contract.low) != action_dim:
        raise CheckpointError(f"{path}: the action contract has {len(contract.low)} bounds for "
                              f"{action_dim}-dim actions")
    return contract


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _tensors_to_save(model: CapeModel, include_frozen_encoder: bool) -> dict[str, torch.Tensor]:
    state = model.state_dict()
    skip_encoder = model.encoder.frozen and not include_frozen_encoder
    return {k: v.detach().cpu().contiguous() for k, v in state.items()
            if not (skip_encoder and k.startswith("encoder."))}


def _weights_digest(tensors: dict[str, torch.Tensor]) -> str:
    digest = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name]
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        digest.update(t.contiguous().view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


def _read_header(path: Path) -> dict[str, Any]:
    """Parse the safetensors header ourselves so truncation is reported precisely."""
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist (fix: pass a path to a .safetensors file)")
    size = path.stat().st_size
    with path.open("rb") as f:
        raw = f.read(8)
        if len(raw) < 8:
            raise CheckpointError(f"{path} is truncated: {size} bytes, not even a safetensors header")
        (n,) = struct.unpack("<Q", raw)
        if n > _MAX_HEADER or 8 + n > size:
            raise CheckpointError(f"{path} is truncated or not a safetensors file: header of {n} bytes, "
                                  f"file of {size}")
        try:
            header = json.loads(f.read(n))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{path} is corrupt: its header is not valid JSON ({exc})") from exc
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"]
    if 8 + n + max(ends, default=0) > size:
        raise CheckpointError(f"{path} is truncated: tensors need {8 + n + max(ends)} bytes, file has {size}")
    return header


def _check_format(path: Path, meta: dict[str, str]) -> dict[str, str]:
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a safetensors file but not a CAPE checkpoint (no '{FORMAT}' header)")
    version = meta.get("format_version")
    if version != str(FORMAT_VERSION):
        raise CheckpointError(f"{path} has checkpoint format version {version}; this CAPE reads version "
                              f"{FORMAT_VERSION} (fix: re-save it with a matching CAPE release)")
    return meta


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no __iter__
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is corrupt: {exc}") from exc


def _load_state(model: CapeModel, tensors: dict[str, torch.Tensor], path: Path, has_encoder: bool) -> None:
    expected = model.state_dict()
    if not has_encoder and model.encoder.frozen:
        expected = {k: v for k, v in expected.items() if not k.startswith("encoder.")}
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    wrong = [f"{k}: file {tuple(tensors[k].shape)} vs config {tuple(v.shape)}"
             for k, v in expected.items() if k in tensors and tensors[k].shape != v.shape]
    if missing or unexpected or wrong:
        raise CheckpointError(f"{path}: weights do not match the stored config — missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}, shape mismatches {wrong[:5]}")
    model.load_state_dict(tensors, strict=False)
