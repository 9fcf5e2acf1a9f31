"""Atomic writes: a temp file in the target folder, then an os.replace rename.

A crash or a full disk leaves the old file (or none), never half a file; two writers of one target each
use their own temp file. A killed writer leaves its temp file behind: `remove_stale_temps` clears them.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from cape_client.mpc import nan_to_none
from safetensors.torch import save_file


def save_safetensors_atomic(tensors: dict[str, torch.Tensor], path: str | Path, metadata: dict[str, str]) -> Path:
    """Write `tensors` with string `metadata` to `path` atomically; returns the path. The same tensors and
    metadata give the same bytes (`_sort_metadata`)."""
    with _replacing(Path(path)) as tmp:
        save_file(tensors, tmp, metadata=metadata)
        _sort_metadata(tmp)
    return Path(path)


def _sort_metadata(path: Path) -> None:
    """Put the header's metadata keys in sorted order, in place. safetensors writes them from a hash map, in
    an order that changes from one process to the next, so equal files would differ byte for byte. Sorting
    changes no key, value or length: the JSON is rewritten compactly, as safetensors writes it, within the
    header's padding (left as written should it not fit, which equal content cannot)."""
    with path.open("r+b") as f:
        (size,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(size))
        if "__metadata__" not in header:
            return
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
        text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
        if len(text) <= size:
            f.seek(8)
            f.write(text + b" " * (size - len(text)))


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically; returns the path."""
    with _replacing(Path(path)) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: Path | None, data: dict[str, Any]) -> None:
    """`data` as a results JSON at `path` (None: nothing), atomically; a symlink at `path` is replaced, not
    written through. NaN (e.g. a success rate over an empty subset) is not JSON: it is written as null."""
    if path is None:
        return
    write_text_atomic(path, json.dumps(nan_to_none(data), indent=2, default=_jsonable, allow_nan=False) + "\n")
    print(f"wrote {path}")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def remove_stale_temps(folder: str | Path, target: str) -> list[Path]:
    """Delete the temp files that interrupted writes of `folder`/`target` left (a kill -9 skips their clean-up).

    `target` is a file name or a glob over names ("model.step-*.safetensors"). Only safe while nothing else
    writes those targets: a live writer's temp file looks the same. Returns the files removed."""
    stale = sorted(Path(folder).glob(f".{target}.*.tmp"))
    for tmp in stale:
        tmp.unlink(missing_ok=True)
    return stale


@contextmanager
def _replacing(path: Path) -> Iterator[Path]:
    """A fresh temp file beside `path`; renamed onto `path` when the block ends without an error."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        _fsync(tmp)  # the data is on disk before the rename makes it the file: a power cut keeps old or new
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
