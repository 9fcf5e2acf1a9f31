"""Checkpoints: one safetensors file, its JSON header holding config, action statistics and metadata.

Loading parses JSON and raw tensors only (no pickle, no code runs). Writes are atomic (temp file + rename).
A frozen pretrained encoder is not stored (it is loaded from its source) unless `include_frozen_encoder`.
"""

from __future__ import annotations

import hashlib
import json
import math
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
from cape.threads import ThreadSetting, install

# where the bundled models live (cape.BUNDLED_MODELS): a missing one there means a broken install
ASSETS = Path(__file__).resolve().parent / "assets"

FORMAT = "cape-checkpoint"
FORMAT_VERSION = 1
_MAX_HEADER = 100 * 1024 * 1024
# Bytes per element of each safetensors dtype: a header's shapes must fill exactly the bytes it points at.
_DTYPE_BYTES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E4M3": 1, "F8_E5M2": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
                "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}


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
    shapes = {k: tuple(v["shape"]) for k, v in header.items() if k != "__metadata__"}
    has_encoder = any(k.startswith("encoder.") for k in shapes)
    _check_sizes(config, shapes, path, has_encoder)  # before anything is allocated
    tensors = _read_tensors(path)
    if _weights_digest(tensors) != meta.get("weights_sha256"):
        raise CheckpointError(f"{path}: weights do not match their stored sha256 (the file is corrupt)")
    model = CapeModel(config, pretrained=pretrained_encoder and not has_encoder)
    model.load_state_dict(tensors, strict=False)  # _check_sizes matched every stored name and shape
    model.set_action_contract(_read_contract(meta, path, config.action_dim))
    model.checkpoint_info = CheckpointInfo(path, file_sha256(path), int(meta["format_version"]),
                                           json.loads(meta.get("metadata", "{}")))
    return model.to(device).eval()


def load_model(path: Path, threads: ThreadSetting | None = None, bf16: bool = False) -> CapeModel:
    """A checkpoint to plan with, as `cape plan`, `cape eval` and `cape bench` load it: torch's threads set
    first (`threads`), the model in eval mode, its weights cast to bf16 with `bf16`."""
    install(threads)
    if not path.is_file() and path.resolve().parent == ASSETS:
        raise CheckpointError(f"the bundled checkpoint {path} is missing: reinstall cape, or train a model "
                              "(docs/training.md) and pass --checkpoint")
    model = load_checkpoint(path).eval()
    return model.cast(torch.bfloat16) if bf16 else model


def data_info(model: CapeModel) -> dict[str, Any]:
    """The training data's metadata a loaded checkpoint records (its generator, image size, state names...);
    {} for a model that was not loaded from a file or whose run recorded none."""
    info = getattr(model, "checkpoint_info", None)
    return info.metadata.get("data_info", {}) if info is not None else {}


def read_checkpoint_header(path: str | Path) -> dict[str, str]:
    """The CAPE header of a checkpoint (config, weights_sha256, metadata... as JSON strings), reading no tensors."""
    path = Path(path)
    return _check_format(path, _read_header(path).get("__metadata__", {}))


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


def check_checkpoint_path(path: Path, fix: str = "pass a path to a .safetensors file") -> None:
    """A CheckpointError naming what `path` is when it is not a file (missing, or a folder); `fix` ends it."""
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a folder, not a checkpoint file (a training run's folder "
                              f"holds its model as {path / 'model.safetensors'}; fix: {fix})")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist (fix: {fix})")


def _read_header(path: Path) -> dict[str, Any]:
    """Parse the safetensors header ourselves so truncation is reported precisely."""
    check_checkpoint_path(path)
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
    ends = [_entry_end(path, k, v) for k, v in header.items() if k != "__metadata__"]
    if 8 + n + max(ends, default=0) > size:
        raise CheckpointError(f"{path} is truncated: tensors need {8 + n + max(ends)} bytes, file has {size}")
    return header


def _entry_end(path: Path, name: str, entry: Any) -> int:
    """Where tensor `name`'s bytes end; its shape must fill exactly its byte range, so shapes bound memory."""
    try:
        shape, (start, end) = [int(d) for d in entry["shape"]], entry["data_offsets"]
        numel = math.prod(shape)
        itemsize = _DTYPE_BYTES[entry["dtype"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path} is corrupt: tensor {name!r} has a malformed header entry ({exc!r})") from exc
    if min(shape, default=0) < 0 or not 0 <= start <= end or end - start != numel * itemsize:
        raise CheckpointError(f"{path} is corrupt: tensor {name!r} of shape {shape} ({entry['dtype']}) needs "
                              f"{numel * itemsize} bytes, its header gives it {end - start}")
    return int(end)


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


def _check_sizes(config: CapeConfig, shapes: dict[str, tuple[int, ...]], path: Path, has_encoder: bool) -> None:
    """The config's model, built on the meta device (no memory), must have exactly the file's tensors.

    So a header whose config claims a far larger model than its weights (d_model 4096 over tiny tensors)
    is refused before any allocation: the tensors in the file bound the memory a load takes.
    """
    depth = config.n_ctx_layers + config.n_dec_layers + (len(config.conv_channels) if config.encoder == "conv" else 0)
    if depth > len(shapes):  # every layer holds tensors; checked first, as building 10^6 layers takes long
        raise CheckpointError(f"{path}: weights do not match the stored config — it asks for {depth} layers, the "
                              f"file holds only {len(shapes)} tensors (the file is corrupt or forged)")
    with torch.device("meta"):
        blueprint = CapeModel(config, pretrained=False)
    skip_encoder = blueprint.encoder.frozen and not has_encoder  # a frozen encoder loads from its source
    expected = {k: tuple(v.shape) for k, v in blueprint.state_dict().items()
                if not (skip_encoder and k.startswith("encoder."))}
    missing = sorted(set(expected) - set(shapes))
    unexpected = sorted(set(shapes) - set(expected))
    wrong = [f"{k}: file {shapes[k]} vs config {v}" for k, v in expected.items() if k in shapes and shapes[k] != v]
    if missing or unexpected or wrong:
        claimed, held = (sum(math.prod(v) for v in d.values()) for d in (expected, shapes))
        raise CheckpointError(f"{path}: weights do not match the stored config — the config describes "
                              f"{claimed:,} stored values, the file holds {held:,}; missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}, shape mismatches {wrong[:5]}")
