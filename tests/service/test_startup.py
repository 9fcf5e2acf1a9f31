"""Startup settings fail fast (issue 12, item 7): a bad CAPE_* value exits 2 with one line, before any model loads.

A device this machine lacks kept the server up but never ready; blank-only API keys started an open server.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from pydantic import ValidationError

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
CAPE = [sys.executable, "-c", "import sys; from cape.cli import main; sys.exit(main())"]


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A developer's CAPE_* variables must not change what these tests read."""
    for name in [k for k in os.environ if k.startswith("CAPE_")]:
        monkeypatch.delenv(name)
    yield


def _refused(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> str:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError) as info:
        Settings()
    return str(info.value)


def _fake_gpus(monkeypatch: pytest.MonkeyPatch, count: int) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)


# --- CAPE_DEVICE ----------------------------------------------------------------------------------------------


def test_a_device_torch_does_not_know_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    msg = _refused(monkeypatch, "CAPE_DEVICE", "garbage")
    assert "CAPE_DEVICE: device 'garbage' is not a device torch knows" in msg and "fix: use cpu" in msg


def test_cuda_without_a_gpu_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_gpus(monkeypatch, 0)
    msg = _refused(monkeypatch, "CAPE_DEVICE", "cuda")
    assert "CUDA is not available on this machine" in msg and "fix: use cpu" in msg


def test_a_gpu_index_this_machine_lacks_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_gpus(monkeypatch, 1)
    msg = _refused(monkeypatch, "CAPE_DEVICE", "cuda:7")
    assert "device 'cuda:7': this machine has 1 CUDA device (cuda:0" in msg
    monkeypatch.setenv("CAPE_DEVICE", "cuda:0")
    assert Settings().device == "cuda:0"  # a GPU it has is accepted
    monkeypatch.setenv("CAPE_DEVICE", " cuda ")
    assert Settings().device == "cuda"


def test_a_device_kind_the_model_cannot_run_on_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    assert "CAPE runs on cpu, cuda, mps, not meta" in _refused(monkeypatch, "CAPE_DEVICE", "meta")


def test_cpu_is_accepted() -> None:
    assert Settings().device == "cpu"
    assert Settings(device="cpu").device == "cpu"


# --- CAPE_API_KEYS ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [" , ,", ",", "   "])
def test_only_blank_api_keys_are_refused(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    msg = _refused(monkeypatch, "CAPE_API_KEYS", value)
    assert "holds only blank keys" in msg and "unset it or set it empty for an open server" in msg


def test_blank_keys_in_a_list_are_refused_too() -> None:
    with pytest.raises(ValidationError, match="holds only blank keys"):
        Settings(api_keys=["", " "])


def test_unset_or_empty_keys_mean_an_open_server(monkeypatch: pytest.MonkeyPatch) -> None:
    assert Settings().api_keys == []
    monkeypatch.setenv("CAPE_API_KEYS", "")
    assert Settings().api_keys == []
    assert Settings(api_keys=[]).api_keys == []
    monkeypatch.setenv("CAPE_API_KEYS", "alpha, ,beta,")  # blanks between real keys are dropped
    assert Settings().api_keys == ["alpha", "beta"]


# --- `cape serve` as an operator runs it --------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "value", "reason"), [
    ("CAPE_DEVICE", "garbage", "CAPE_DEVICE: device 'garbage' is not a device torch knows"),
    ("CAPE_DEVICE", "cuda:99", "CAPE_DEVICE: device 'cuda:99': "),  # no CUDA here, or not 100 GPUs
    ("CAPE_API_KEYS", " , ,", "CAPE_API_KEYS=' , ,' holds only blank keys"),
    ("CAPE_CHECKPOINT", "{tmp}", "checkpoint {tmp} is a folder, not a checkpoint file"),
    ("CAPE_MAX_BATCH", "lots", "CAPE_MAX_BATCH='lots': Input should be a valid integer"),
])
def test_cape_serve_exits_2_at_once_with_one_line(tmp_path: Path, name: str, value: str, reason: str) -> None:
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("CAPE_")}, "CAPE_THREADS": "1",
           "HF_HUB_OFFLINE": "1", name: value.format(tmp=tmp_path)}
    t0 = time.monotonic()
    proc = subprocess.run([*CAPE, "serve", "--port", "0"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=90, check=False)  # a server that started would run on past the timeout
    elapsed = time.monotonic() - t0
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("cape serve: error: "), proc.stderr[-2000:]
    assert reason.format(tmp=tmp_path) in lines[0]
    assert elapsed < 60, elapsed  # the imports only (about 5 s here); no model was loaded, no port bound
