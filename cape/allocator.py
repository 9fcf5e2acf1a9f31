"""Keep freed tensor buffers in the process (glibc malloc), so each forward does not page-fault them back in.

A CEM iteration allocates and frees the same multi-megabyte activations (N * H rows of the MLP's hidden
layer: 4.6 MB at the paper preset, 12 MB for 8 demo problems in lockstep) over and over. glibc serves
blocks that large with mmap and hands them back on free, or trims them off the heap top, so the next
forward touches fresh zeroed pages: measured here, a bf16 Linear + GELU pair ran 4.1 ms instead of
1.9 ms, and whole plans 0-23 % slower depending on preset and dtype (docs/benchmarks.md). Raising the
mmap and trim thresholds keeps those blocks on the heap for reuse, as PyTorch's CUDA caching allocator
does for GPU memory.

Every `cape` command calls `keep_freed_memory()` at start; library users may call it themselves.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from pathlib import Path

# glibc's mallopt parameter numbers (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# The largest mmap threshold glibc accepts on 64-bit (HEAP_MAX_SIZE / 2); bigger blocks still use mmap.
MAX_MMAP_THRESHOLD = 32 * 1024 * 1024
# Free memory kept at the heap top before it is returned to the OS; mallopt takes a C int.
DEFAULT_TRIM_THRESHOLD = 1024 * 1024 * 1024
_INT_MAX = 2**31 - 1
# Set either to tune glibc yourself, or CAPE_MALLOC=system to keep its defaults (e.g. to measure the
# difference); then this module leaves malloc alone.
_USER_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
OPT_OUT = "CAPE_MALLOC"


def keep_freed_memory(trim_threshold: int = DEFAULT_TRIM_THRESHOLD) -> bool:
    """Raise glibc's mmap threshold to its maximum and the trim threshold to `trim_threshold` bytes.

    Returns True when applied; False where there is no glibc (macOS, musl), the user set the
    MALLOC_*_ environment variables, or CAPE_MALLOC=system. Idempotent; affects the whole process
    from the next allocation on.
    """
    if not MAX_MMAP_THRESHOLD <= trim_threshold <= _INT_MAX:
        raise ValueError(f"trim_threshold={trim_threshold}: must be in [{MAX_MMAP_THRESHOLD}, {_INT_MAX}] (at least "
                         "the mmap threshold, or kept blocks are trimmed at once; at most a C int)")
    if any(v in os.environ for v in _USER_VARIABLES) or os.environ.get(OPT_OUT) == "system":
        return False
    mallopt = _mallopt()
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MAX_MMAP_THRESHOLD) and mallopt(_M_TRIM_THRESHOLD, trim_threshold))


# The shape-keyed kernel caches of torch's CPU matmuls: oneDNN's primitive cache and ideep's LRU of them
# (1,024 entries each by default). Every new (rows, dtype) shape adds one, so a server that sees many request
# sizes grows by hundreds of MB (docs/service.md, "Memory"); a few dozen cover one plan's shapes.
KERNEL_CACHE_VARIABLES = ("ONEDNN_PRIMITIVE_CACHE_CAPACITY", "LRU_CACHE_CAPACITY")
DEFAULT_KERNEL_CACHE = 32


def bound_kernel_caches(entries: int = DEFAULT_KERNEL_CACHE) -> dict[str, str]:
    """Cap torch's CPU kernel caches at `entries` each, unless the variables are set already; returns what
    they are. Takes effect only before the process's first matmul (the caches read them once)."""
    if entries < 1:
        raise ValueError(f"kernel cache entries={entries}: must be >= 1 (a plan needs a few dozen)")
    return {name: os.environ.setdefault(name, str(entries)) for name in KERNEL_CACHE_VARIABLES}


def resident_bytes() -> int | None:
    """This process's resident set size (Linux /proc), or None where it cannot be read."""
    try:
        return int(Path("/proc/self/statm").read_bytes().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def release_free_memory() -> bool:
    """Hand the heap's free pages back to the OS (glibc malloc_trim); False where there is no glibc.

    The counterpart of `keep_freed_memory`, for after a rare big request: its freed activations would
    otherwise stay resident for good."""
    libc = _libc()
    if libc is None or not hasattr(libc, "malloc_trim"):
        return False
    libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    libc.malloc_trim(0)
    return True


def _libc() -> ctypes.CDLL | None:
    # find_library needs ldconfig or a compiler, which slim images lack; glibc's soname is stable
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def _mallopt() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    libc = _libc()
    func = getattr(libc, "mallopt", None)
    if func is None:  # not glibc
        return None
    func.argtypes, func.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return func
