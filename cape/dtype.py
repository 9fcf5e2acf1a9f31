"""Which dtype the model runs in: the one place the rule lives (server's CAPE_DTYPE, `cape serve/plan --dtype`).

`auto` picks bf16 where bf16 matrix products are native and fp32 elsewhere. Measured: on a CPU with AMX,
bf16 plans are 2-3x faster than fp32 (docs/benchmarks.md); on a Xeon with AVX-512 but neither AMX-BF16 nor
AVX512-BF16 (issue 16), the same bf16 plan was 3.5x *slower*, because every product is emulated.

    choose_dtype("auto", "cpu")  # DtypeChoice(dtype='bf16', reason='auto: this CPU has native bf16 ...')
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import torch

Dtype = Literal["fp32", "bf16"]
DtypeRequest = Literal["auto", "fp32", "bf16"]
DTYPE_REQUESTS: tuple[str, ...] = get_args(DtypeRequest)
DEFAULT_DTYPE: DtypeRequest = "auto"
TORCH_DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}

CPUINFO = Path("/proc/cpuinfo")
# /proc/cpuinfo flags that make bf16 matmuls native on x86 (oneDNN uses them; without them bf16 is emulated).
NATIVE_BF16_FLAGS: dict[str, str] = {"amx_bf16": "AMX-BF16", "avx512_bf16": "AVX512-BF16"}
# The flags a benchmark records so a table says what its CPU could do (cape bench plan --json).
BENCH_FLAGS = ("amx_bf16", "amx_tile", "avx512_bf16", "avx512f", "avx2")


class CpuInfoError(OSError):
    """The CPU's model and flags cannot be read here (not Linux, or /proc/cpuinfo unreadable)."""


@dataclass(frozen=True)
class CpuInfo:
    """The first processor's entry of /proc/cpuinfo (every core of one machine has the same flags)."""

    model: str
    flags: frozenset[str]

    def __post_init__(self) -> None:
        if not isinstance(self.flags, frozenset):
            raise TypeError(f"CpuInfo.flags must be a frozenset, got {type(self.flags).__name__}")

    def summary(self) -> dict[str, object]:
        """The model name and, for each flag in BENCH_FLAGS, whether this CPU has it (for benchmark JSON)."""
        return {"cpu_model": self.model, "cpu_flags": {f: f in self.flags for f in BENCH_FLAGS}}


@dataclass(frozen=True)
class DtypeChoice:
    """The dtype the model runs in and why, as the server logs it and /v1/info reports it."""

    dtype: Dtype
    reason: str

    def __post_init__(self) -> None:
        if self.dtype not in TORCH_DTYPES:
            raise ValueError(f"DtypeChoice.dtype {self.dtype!r}: must be one of {', '.join(TORCH_DTYPES)}")
        if not self.reason:
            raise ValueError("DtypeChoice.reason must say why this dtype was chosen")

    @property
    def torch_dtype(self) -> torch.dtype:
        return TORCH_DTYPES[self.dtype]


def read_cpu_info(path: Path | None = None) -> CpuInfo:
    """Model name and flags of the first processor in /proc/cpuinfo; raises CpuInfoError with why."""
    path = path or CPUINFO
    if not sys.platform.startswith("linux"):
        raise CpuInfoError(f"CPU flags are read from /proc/cpuinfo, which {sys.platform} does not have")
    model, flags = "unknown", None
    try:
        with path.open(encoding="utf-8", errors="replace") as f:
            for line in f:  # stop after the first processor: the kernel builds the file as it is read
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name":
                    model = value.strip()
                elif key == "flags":
                    flags = frozenset(value.split())
                if not line.strip() and flags is not None:
                    break
    except OSError as exc:
        raise CpuInfoError(f"cannot read {path} ({exc.strerror or exc})") from exc
    if flags is None:
        raise CpuInfoError(f"{path} has no 'flags' line (not an x86 CPU?)")
    return CpuInfo(model, flags)


def native_bf16(flags: frozenset[str]) -> list[str]:
    """Names of the native bf16 matmul features among `flags` (empty: bf16 is emulated, slower than fp32)."""
    return [name for flag, name in NATIVE_BF16_FLAGS.items() if flag in flags]


def choose_dtype(requested: str, device: str, cpu_flags: frozenset[str] | None = None) -> DtypeChoice:
    """fp32/bf16 as requested; `auto`: bf16 on CUDA and on CPUs with native bf16 matmul, fp32 elsewhere.

    `cpu_flags` defaults to this machine's (read_cpu_info); they only matter on the CPU.
    """
    if requested not in DTYPE_REQUESTS:
        raise ValueError(f"dtype {requested!r}: choose one of {', '.join(DTYPE_REQUESTS)} "
                         "(auto = bf16 where the hardware has native bf16 matmul, fp32 elsewhere)")
    kind = device.split(":", 1)[0]
    if requested != "auto":
        return DtypeChoice(requested, f"requested {requested}{_slow_bf16_note(requested, kind, cpu_flags)}")
    if kind == "cuda":
        return DtypeChoice("bf16", "auto: bf16 on CUDA")
    if kind != "cpu":
        return DtypeChoice("fp32", f"auto: fp32 on {kind} (bf16 is chosen only on CUDA and on CPUs with "
                                   "native bf16 matmul)")
    return _choose_on_cpu(cpu_flags)


def _choose_on_cpu(cpu_flags: frozenset[str] | None) -> DtypeChoice:
    try:
        flags = _flags(cpu_flags)
    except CpuInfoError as exc:
        return DtypeChoice("fp32", f"auto: fp32, since the CPU's bf16 support is unknown: {exc}")
    if names := native_bf16(flags):
        return DtypeChoice("bf16", f"auto: this CPU has native bf16 matmul ({', '.join(names)})")
    return DtypeChoice("fp32", "auto: fp32, this CPU has neither AMX-BF16 nor AVX512-BF16 (bf16 would be "
                               "emulated, measured 3.5x slower than fp32 on such a CPU)")


def _slow_bf16_note(requested: str, kind: str, cpu_flags: frozenset[str] | None) -> str:
    """A warning inside the reason when bf16 was asked for on a CPU that emulates it (honoured anyway)."""
    if requested != "bf16" or kind != "cpu":
        return ""
    try:
        if native_bf16(_flags(cpu_flags)):
            return ""
    except CpuInfoError:
        return ""
    return "; this CPU has neither AMX-BF16 nor AVX512-BF16, so bf16 is likely slower than fp32 (try auto)"


def _flags(cpu_flags: frozenset[str] | None) -> frozenset[str]:
    return read_cpu_info().flags if cpu_flags is None else frozenset(cpu_flags)
