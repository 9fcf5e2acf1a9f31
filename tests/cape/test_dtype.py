"""cape/dtype.py: auto picks bf16 on CUDA and on CPUs with native bf16 matmul, fp32 elsewhere (CPU flags mocked)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cape import dtype as dtype_module
from cape.dtype import CpuInfo, CpuInfoError, DtypeChoice, choose_dtype, read_cpu_info

# Trimmed /proc/cpuinfo entries of real CPUs; the second processor's flags differ so a test can tell
# that only the first entry is read.
BASE = "fpu vme sse sse2 ssse3 sse4_1 sse4_2 avx fma avx2"
AVX512 = f"{BASE} avx512f avx512dq avx512cd avx512bw avx512vl avx512_vnni"
CPUS = {
    "amx": f"{AVX512} avx512_bf16 amx_bf16 amx_tile amx_int8",
    "avx512_bf16": f"{AVX512} avx512_bf16",
    "avx512_only": AVX512,
    "no_flags": "",
}


def cpuinfo_text(flags: str, model: str = "Intel(R) Xeon(R) Platinum 8480+") -> str:
    entry = "processor\t: {n}\nvendor_id\t: GenuineIntel\nmodel name\t: {model}\nflags\t\t: {flags}\n\n"
    return entry.format(n=0, model=model, flags=flags) + entry.format(n=1, model="other", flags="amx_bf16")


@pytest.fixture
def cpuinfo(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Point the reader at a fake /proc/cpuinfo with the given flags."""

    def write(flags: str) -> Path:
        path = tmp_path / "cpuinfo"
        path.write_text(cpuinfo_text(flags))
        monkeypatch.setattr(dtype_module, "CPUINFO", path)
        return path

    return write


@pytest.mark.parametrize(("cpu", "expected", "named"), [
    ("amx", "bf16", "AMX-BF16"),
    ("avx512_bf16", "bf16", "AVX512-BF16"),
    ("avx512_only", "fp32", "neither AMX-BF16 nor AVX512-BF16"),
    ("no_flags", "fp32", "neither AMX-BF16 nor AVX512-BF16"),
])
def test_auto_on_cpu_follows_the_native_bf16_flags(cpuinfo, cpu, expected, named):
    cpuinfo(CPUS[cpu])
    choice = choose_dtype("auto", "cpu")
    assert choice.dtype == expected and named in choice.reason and choice.reason.startswith("auto")


def test_flags_passed_in_are_used_instead_of_the_machine(cpuinfo):
    cpuinfo(CPUS["amx"])
    assert choose_dtype("auto", "cpu", frozenset(AVX512.split())).dtype == "fp32"
    cpuinfo(CPUS["avx512_only"])
    assert choose_dtype("auto", "cpu", frozenset({"amx_bf16"})).dtype == "bf16"


def test_unreadable_cpuinfo_means_fp32_and_says_why(tmp_path, monkeypatch):
    monkeypatch.setattr(dtype_module, "CPUINFO", tmp_path / "missing")
    choice = choose_dtype("auto", "cpu")
    assert choice.dtype == "fp32" and "cannot read" in choice.reason and "missing" in choice.reason


def test_cpuinfo_without_flags_means_fp32(tmp_path, monkeypatch):
    path = tmp_path / "cpuinfo"
    path.write_text("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd\n\n")  # an Arm entry
    monkeypatch.setattr(dtype_module, "CPUINFO", path)
    choice = choose_dtype("auto", "cpu")
    assert choice.dtype == "fp32" and "no 'flags' line" in choice.reason


def test_other_operating_systems_get_fp32_with_the_reason(cpuinfo, monkeypatch):
    cpuinfo(CPUS["amx"])  # even with AMX flags in the file: only Linux has /proc/cpuinfo
    monkeypatch.setattr(dtype_module.sys, "platform", "darwin")
    choice = choose_dtype("auto", "cpu")
    assert choice.dtype == "fp32" and "darwin" in choice.reason


@pytest.mark.parametrize("device", ["cuda", "cuda:1"])
def test_auto_on_cuda_is_bf16_whatever_the_cpu(cpuinfo, device):
    cpuinfo(CPUS["no_flags"])
    assert choose_dtype("auto", device) == DtypeChoice("bf16", "auto: bf16 on CUDA")


def test_auto_on_another_device_is_fp32(cpuinfo):
    cpuinfo(CPUS["amx"])
    choice = choose_dtype("auto", "mps")
    assert choice.dtype == "fp32" and "mps" in choice.reason


def test_explicit_dtypes_are_honoured(cpuinfo):
    cpuinfo(CPUS["amx"])
    assert choose_dtype("fp32", "cpu") == DtypeChoice("fp32", "requested fp32")
    assert choose_dtype("bf16", "cpu") == DtypeChoice("bf16", "requested bf16")
    assert choose_dtype("fp32", "cuda").dtype == "fp32"


def test_explicit_bf16_on_a_cpu_that_emulates_it_is_honoured_with_a_warning(cpuinfo):
    cpuinfo(CPUS["avx512_only"])
    choice = choose_dtype("bf16", "cpu")
    assert choice.dtype == "bf16" and "likely slower than fp32" in choice.reason
    assert "slower" not in choose_dtype("bf16", "cuda").reason


def test_an_unknown_request_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="'fp16': choose one of auto, fp32, bf16"):
        choose_dtype("fp16", "cpu")


def test_read_cpu_info_reads_the_first_processor(cpuinfo):
    info = read_cpu_info(cpuinfo(CPUS["avx512_only"]))
    assert info.model == "Intel(R) Xeon(R) Platinum 8480+"
    assert "avx512f" in info.flags and "amx_bf16" not in info.flags  # processor 1's flags are not mixed in
    assert info.summary() == {"cpu_model": info.model, "cpu_flags": {
        "amx_bf16": False, "amx_tile": False, "avx512_bf16": False, "avx512f": True, "avx2": True}}


def test_read_cpu_info_raises_a_specific_error(tmp_path):
    with pytest.raises(CpuInfoError, match="cannot read"):
        read_cpu_info(tmp_path / "missing")


def test_dataclasses_validate():
    assert DtypeChoice("bf16", "why").torch_dtype is torch.bfloat16
    with pytest.raises(ValueError, match="must be one of fp32, bf16"):
        DtypeChoice("fp16", "why")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="say why"):
        DtypeChoice("fp32", "")
    with pytest.raises(TypeError, match="frozenset"):
        CpuInfo("x", {"avx2"})  # type: ignore[arg-type]
