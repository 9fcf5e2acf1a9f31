"""Which torch devices a model can be put on here: the one place the rule lives (the server's CAPE_DEVICE).

A device that this machine lacks (`cuda` without a GPU, `cuda:7` on a one-GPU machine) or that torch does
not know (`garbage`) is refused when the setting is read, so a server exits at start naming it instead of
running without ever becoming ready.

    check_device("cpu")      # 'cpu'
    check_device("cuda:7")   # DeviceError: cuda:7 ... this machine has 1 CUDA device (cuda:0)
"""

from __future__ import annotations

import torch

from cape.errors import CapeInputError

SUPPORTED_KINDS = ("cpu", "cuda", "mps")
_FIX = "fix: use cpu, cuda or cuda:N for a GPU this machine has"


class DeviceError(CapeInputError):
    """A device name torch does not know, or a device this machine does not have."""

    def __init__(self, message: str) -> None:
        super().__init__(message, "device")


def check_device(name: str) -> str:
    """`name` in torch's canonical spelling ('cuda:0', 'cpu') when this machine has it; DeviceError otherwise."""
    try:
        device = torch.device(name.strip())
    except (RuntimeError, ValueError, TypeError) as exc:
        raise DeviceError(f"device {name!r} is not a device torch knows ({_FIX})") from exc
    if device.type not in SUPPORTED_KINDS:
        raise DeviceError(f"device {name!r}: CAPE runs on {', '.join(SUPPORTED_KINDS)}, not {device.type} ({_FIX})")
    if device.type == "cuda":
        _check_cuda(name, device.index)
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise DeviceError(f"device {name!r}: this machine has no MPS (Apple GPU) backend ({_FIX})")
    return str(device)


def _check_cuda(name: str, index: int | None) -> None:
    if not torch.cuda.is_available():
        built = f"torch {torch.__version__} built for CUDA {torch.version.cuda}" if torch.version.cuda else \
            f"torch {torch.__version__} built without CUDA"
        raise DeviceError(f"device {name!r}: CUDA is not available on this machine ({built}, no usable GPU "
                          "found; fix: use cpu, or run where a GPU and its driver are visible)")
    count = torch.cuda.device_count()
    if index is not None and index >= count:
        have = f"cuda:0..cuda:{count - 1}" if count > 1 else "cuda:0"
        raise DeviceError(f"device {name!r}: this machine has {count} CUDA device{'s' * (count != 1)} ({have}; "
                          f"fix: use one of them, or cuda for the first)")
