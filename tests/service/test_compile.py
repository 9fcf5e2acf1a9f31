"""CAPE_COMPILE: the worker compiles each model's default plan before it is ready; those plans match eager's."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from cape import compiled as compiled_module
from cape.cli import build_parser
from service.settings import Settings
from tests.service.conftest import server_settings
from tests.support.live import LiveServer, tiny_checkpoint_at


def test_compile_is_off_unless_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CAPE_COMPILE", raising=False)
    assert Settings().compile is False
    monkeypatch.setenv("CAPE_COMPILE", "1")
    assert Settings().compile is True
    assert build_parser().parse_args(["serve", "--compile"]).compile is True
    assert build_parser().parse_args(["serve"]).compile is None  # CAPE_COMPILE decides


def test_a_compiled_server_plans_as_the_eager_one(tiny_checkpoint, server, b64, caplog, inductor_cache) -> None:
    caplog.set_level(logging.INFO, logger="cape.service")
    live = LiveServer(server_settings(tiny_checkpoint, compile=True, default_horizon=3, default_samples=16))
    try:
        live.start(timeout=600)  # a cold compile: ~30 s on two idle cores, minutes on busy ones
        _plans_as(live, server, b64, caplog)
    finally:
        live.stop()


def _plans_as(live: LiveServer, server: LiveServer, b64: list[str], caplog: pytest.LogCaptureFixture) -> None:
    compiled = [r for r in caplog.records if r.getMessage() == "predictor compiled"]
    assert compiled and set(compiled[0].compile_s) == {"decode_final 1x16x3", "decode_final 1x1x3"}  # type: ignore[attr-defined]
    req = {"image": b64[0], "goal": b64[3], "seed": 3, "horizon": 3, "samples": 16}  # the compiled shape
    fast, eager = (s.client.post("/v1/plan", json=req).json() for s in (live, server))
    assert np.allclose(fast["plan"], eager["plan"], atol=1e-3) and abs(fast["cost"] - eager["cost"]) < 1e-4


def test_a_failed_compile_serves_eagerly_and_says_why(b64, caplog, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Also: the warm-up compiles CEM's shapes where the model's default planner is the inverse head."""
    def no_compiler(fn, **_):
        def fail(ctx, actions):
            if actions.shape[1] == 1:  # the final mean, which the inverse planner's cost also runs: eager
                return fn(ctx, actions)
            raise RuntimeError("InvalidCxxCompiler: No working C++ compiler found")
        return fail

    monkeypatch.setattr(compiled_module.torch, "compile", no_compiler)
    caplog.set_level(logging.INFO, logger="cape.service")
    ckpt = tiny_checkpoint_at(tmp_path / "inverse.safetensors", inverse_hidden=16)
    live = LiveServer(server_settings(ckpt, compile=True, default_horizon=3)).start()
    try:
        _serves_eagerly(live, b64, caplog)
    finally:
        live.stop()


def _serves_eagerly(live: LiveServer, b64: list[str], caplog: pytest.LogCaptureFixture) -> None:
    assert live.client.get("/v1/info").json()["default_planner"] == "inverse"
    assert any("planning eagerly" in r.getMessage() and "g++" in r.getMessage() for r in caplog.records)
    assert "decode_final" not in vars(live.worker.engine.model)  # the class's own method again
    r = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[3], "seed": 3, "horizon": 3})
    assert r.status_code == 200, r.text
