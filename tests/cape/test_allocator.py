"""keep_freed_memory: large freed buffers are reused instead of page-faulted back in (glibc only)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cape.allocator import MAX_MMAP_THRESHOLD, _mallopt, keep_freed_memory

# Five demo-preset forwards of 300 candidates in a fresh process; print the minor page faults they caused. On
# the eager path (cape.fused off): its temporaries (addmm's bias copy, GELU's output) are what the allocator
# setting keeps; oneDNN's fused fp32 kernels leave fewer, so the default's count there is low and noisy (700-6,000).
_FAULTS = """
import resource, sys, torch
from cape import CapeConfig, CapeModel, fused, keep_freed_memory
fused.FUSED_DTYPES = ()
applied = keep_freed_memory() if sys.argv[1] == "tuned" else False
torch.set_grad_enabled(False)
model = CapeModel(CapeConfig.preset("demo")).eval()
ctx = model.context(torch.zeros(1, 64, 64, 3, dtype=torch.uint8))
actions = torch.zeros(1, 300, 5, 2)
model.predict(ctx, actions)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    model.predict(ctx, actions)
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> tuple[bool, int]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("MALLOC_") and k not in ("CAPE_MALLOC", "GLIBC_TUNABLES")}
    out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, env=env,
                         check=True).stdout.split()
    return out[0] == "True", int(out[1])


def _huge_pages_always() -> bool:
    path = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    return path.is_file() and "[always]" in path.read_text()


@pytest.mark.skipif(_mallopt() is None, reason="glibc's mallopt")
@pytest.mark.skipif("LD_PRELOAD" in os.environ, reason="another allocator is preloaded")
@pytest.mark.skipif(_huge_pages_always(), reason="2 MB pages: too few faults to compare")
def test_freed_buffers_are_reused_without_page_faults() -> None:
    applied, tuned = _faults("tuned")
    _, default = _faults("default")
    assert applied
    # measured: ~5 000-12 000 faults by default (freed activations trimmed and faulted back in), 0 tuned; the
    # kernel's own reclaim (DAMON runs on these VMs) has added ~750-1 700 to a tuned run: the best of three,
    # against a quarter of the default (without the tuning they are equal)
    for _ in range(2):
        if tuned < default / 4:
            break
        tuned = min(tuned, _faults("tuned")[1])
    assert default > 2_000
    assert tuned < default / 4


@pytest.mark.parametrize(("name", "value"), [("MALLOC_TRIM_THRESHOLD_", "0"), ("CAPE_MALLOC", "system")])
def test_user_malloc_settings_are_respected(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    assert keep_freed_memory() is False


@pytest.mark.parametrize("trim", [MAX_MMAP_THRESHOLD - 1, 2**31, 2**32])  # 2**32 would wrap to 0 as a C int
def test_trim_threshold_out_of_range_is_rejected(trim: int) -> None:
    with pytest.raises(ValueError, match="trim_threshold"):
        keep_freed_memory(trim)


def test_kernel_caches_are_bounded_unless_the_user_set_them(monkeypatch):
    from cape.allocator import KERNEL_CACHE_VARIABLES, bound_kernel_caches

    first, second = KERNEL_CACHE_VARIABLES
    monkeypatch.delenv(first, raising=False)
    monkeypatch.setenv(second, "500")
    assert bound_kernel_caches(16) == {first: "16", second: "500"}
    assert os.environ[first] == "16"
    with pytest.raises(ValueError, match="entries=0"):
        bound_kernel_caches(0)


# In a fresh process (a test process's heap already holds other tests' free memory): RSS in MiB at the start,
# after 200 MiB of heap blocks were touched and freed, and after release_free_memory().
_RELEASE = """
from cape.allocator import keep_freed_memory, release_free_memory, resident_bytes
assert keep_freed_memory()
base = resident_bytes()
blocks = [bytearray(2 * 2**20) for _ in range(100)]  # below mmap's threshold: heap blocks
del blocks
kept = resident_bytes()
assert release_free_memory()
print(base >> 20, kept >> 20, resident_bytes() >> 20)
"""


@pytest.mark.skipif(_mallopt() is None, reason="glibc only")
def test_freed_memory_goes_back_to_the_os_when_released():
    env = {k: v for k, v in os.environ.items() if k not in ("CAPE_MALLOC", "MALLOC_MMAP_THRESHOLD_",
                                                            "MALLOC_TRIM_THRESHOLD_")}
    out = subprocess.run([sys.executable, "-c", _RELEASE], capture_output=True, text=True, env=env, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    base, kept, released = map(int, out.stdout.split())
    assert kept > base + 150, "keep_freed_memory keeps freed heap blocks resident"
    assert released < kept - 150, "release_free_memory hands them back"
