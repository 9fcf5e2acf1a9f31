"""CAPE_DTYPE: auto by default, parsed with a clear error, applied by the worker, logged and in /v1/info."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch
from cape_client.wire import InfoResponse
from pydantic import ValidationError

from cape import dtype as dtype_module
from cape.cli import build_parser
from service.settings import Settings

AMX = "fpu sse2 avx2 avx512f avx512_bf16 amx_bf16 amx_tile"
AVX512_ONLY = "fpu sse2 avx2 avx512f avx512bw avx512vl"


@pytest.fixture
def cpu_flags(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Make the machine look like a CPU with the given /proc/cpuinfo flags."""

    def use(flags: str) -> None:
        path = tmp_path / "cpuinfo"
        path.write_text(f"processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: {flags}\n\n")
        monkeypatch.setattr(dtype_module, "CPUINFO", path)

    return use


@pytest.fixture
def env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    """No CAPE_DTYPE/CAPE_DEVICE from the developer's shell (auto on CUDA: tests/cape/test_dtype.py)."""
    monkeypatch.delenv("CAPE_DTYPE", raising=False)
    monkeypatch.delenv("CAPE_DEVICE", raising=False)
    return monkeypatch


def test_auto_is_the_default(env, cpu_flags):
    cpu_flags(AVX512_ONLY)
    s = Settings()
    assert s.dtype == "auto" and s.dtype_choice.dtype == "fp32"
    cpu_flags(AMX)
    assert Settings().dtype_choice.dtype == "bf16"


@pytest.mark.parametrize(("value", "requested", "chosen"), [
    ("auto", "auto", "fp32"), ("fp32", "fp32", "fp32"), ("bf16", "bf16", "bf16"), (" BF16 ", "bf16", "bf16")])
def test_cape_dtype_from_the_environment(env, cpu_flags, value, requested, chosen):
    cpu_flags(AVX512_ONLY)
    env.setenv("CAPE_DTYPE", value)
    s = Settings()
    assert (s.dtype, s.dtype_choice.dtype) == (requested, chosen)


def test_a_bogus_cape_dtype_is_a_clear_error(env):
    env.setenv("CAPE_DTYPE", "fp16")
    with pytest.raises(ValidationError, match=r"CAPE_DTYPE='fp16' is not one of auto, fp32, bf16 \(fix: "):
        Settings()


def test_cape_serve_takes_dtype():
    assert build_parser().parse_args(["serve", "--dtype", "auto"]).dtype == "auto"
    assert build_parser().parse_args(["serve"]).dtype is None  # CAPE_DTYPE or auto decides
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--dtype", "fp16"])


def test_cape_plan_takes_dtype_and_the_old_flag():
    def dtype(*argv: str) -> str:
        return build_parser().parse_args(["plan", "a.png", "b.png", *argv]).dtype

    assert (dtype(), dtype("--dtype", "fp32"), dtype("--bf16")) == ("auto", "fp32", "bf16")


def test_info_reports_the_auto_choice_and_why(make_server, cpu_flags, caplog):
    cpu_flags(AVX512_ONLY)
    caplog.set_level(logging.INFO, logger="cape.service")
    live = make_server(dtype="auto")
    info = InfoResponse.model_validate(live.client.get("/v1/info").json())
    assert info.dtype == "fp32" and "neither AMX-BF16 nor AVX512-BF16" in (info.dtype_reason or "")
    assert next(p.dtype for p in live.worker.engine.model.parameters()) is torch.float32
    logged = [r for r in caplog.records if getattr(r, "dtype_reason", None) == info.dtype_reason]
    assert logged and logged[0].dtype == "fp32"  # type: ignore[attr-defined]


def test_auto_on_a_bf16_cpu_serves_bf16_weights(make_server, cpu_flags):
    cpu_flags(AMX)
    live = make_server(dtype="auto")
    info = live.client.get("/v1/info").json()
    assert info["dtype"] == "bf16" and "AMX-BF16" in info["dtype_reason"]
    assert next(p.dtype for p in live.worker.engine.model.parameters()) is torch.bfloat16


def test_an_explicit_dtype_is_reported_as_requested(server):
    info = server.client.get("/v1/info").json()  # the test servers pin fp32 (tests/support/live.py)
    assert (info["dtype"], info["dtype_reason"]) == ("fp32", "requested fp32")
