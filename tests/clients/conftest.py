"""Fixtures for the client tests: a tiny checkpoint, PushT frames, REAL uvicorn servers on loopback, and two
misbehaving peers (a socket that never answers, a scripted HTTP stub).

Servers run in a thread of the test process, like tests/service's (a copy, not an import: that conftest
belongs to the service tests and may change shape). The socket is bound before the server starts, so a
client can be pointed at a server that starts later: until uvicorn listens, connections are refused.
"""

from __future__ import annotations

import http.server
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import torch
import uvicorn

from cape import CapeConfig, CapeModel, save_checkpoint
from service import Settings, create_app


class IsolatedSettings(Settings):
    """Settings from init arguments only: a developer's CAPE_* environment must not change what is tested."""

    @classmethod
    def settings_customise_sources(cls, settings_cls: Any, init_settings: Any, *_: Any, **__: Any) -> tuple:
        return (init_settings,)


def server_settings(checkpoint: Path, **overrides: Any) -> Settings:
    """Small CEM defaults so every plan is cheap; one torch thread."""
    base: dict[str, Any] = {
        "checkpoint": checkpoint, "threads": 1, "max_wait_ms": 5, "request_timeout_s": 60, "default_samples": 32,
        "default_iterations": 3, "default_elites": 8, "access_log": False, "max_samples": 256, "max_candidates": 8}
    return IsolatedSettings(**{**base, **overrides})


class LiveServer:
    """uvicorn serving `create_app(settings)` on 127.0.0.1 in a background thread."""

    def __init__(self, settings: Settings, loader: Callable[[Settings], CapeModel] | None = None) -> None:
        self.app = create_app(settings, loader=loader)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))  # bound, not listening: connections are refused until start()
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        config = uvicorn.Config(self.app, log_config=None, access_log=False, loop="asyncio", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def start(self, wait_ready: bool = True, timeout: float = 60) -> LiveServer:
        self.thread.start()
        until(lambda: self.server.started, timeout, "uvicorn did not start")
        if wait_ready:
            until(lambda: httpx.get(f"{self.url}/readyz").status_code == 200, timeout, "server never ready")
        return self

    def stop(self) -> None:
        if self.thread.is_alive():
            self.server.should_exit = True
            self.thread.join(20)
        self.sock.close()


def until(check: Callable[[], bool], timeout: float, message: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if check():
                return
        except httpx.TransportError:
            pass
        time.sleep(0.02)
    raise AssertionError(message)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return save_checkpoint(CapeModel(CapeConfig.preset("tiny")), tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")


@pytest.fixture(scope="session")
def frames() -> list[np.ndarray]:
    """Four real 96 px PushT frames: a reset, then the pusher moving (0 = start, the others goals)."""
    from cape.sim.pusht import PushTSim

    sim = PushTSim(image_size=96)
    sim.reset(np.random.default_rng(0))
    out = [sim.render()]
    for dx in (30.0, 30.0, -20.0):
        sim.step(np.array([dx, 15.0]))
        out.append(sim.render())
    return out


@pytest.fixture(scope="session")
def server(tiny_checkpoint: Path) -> Iterator[LiveServer]:
    """The shared open server (no API keys)."""
    live = LiveServer(server_settings(tiny_checkpoint)).start()
    yield live
    live.stop()


@pytest.fixture
def make_server(tiny_checkpoint: Path) -> Iterator[Callable[..., LiveServer]]:
    """Extra servers with other settings (not started: call .start()); all are stopped after the test."""
    made: list[LiveServer] = []

    def make(loader: Callable[[Settings], CapeModel] | None = None, **overrides: Any) -> LiveServer:
        made.append(LiveServer(server_settings(tiny_checkpoint, **overrides), loader))
        return made[-1]

    yield make
    for live in made:
        live.stop()


@pytest.fixture
def silent_url() -> Iterator[str]:
    """A loopback socket that accepts connections (the kernel's backlog does) and never answers."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(16)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    sock.close()


class Stub:
    """A scripted HTTP server: each request gets the next (status, headers, body) of `script`."""

    def __init__(self, script: list[tuple[int, dict[str, str], bytes]]) -> None:
        self.script, self.times = list(script), []  # times: when each request arrived (monotonic)
        stub = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def _answer(self) -> None:
                stub.times.append(time.monotonic())
                length = int(self.headers.get("content-length") or 0)
                self.rfile.read(length)
                status, headers, body = stub.script.pop(0) if stub.script else (500, {}, b"script exhausted")
                self.send_response(status)
                for k, v in {"content-length": str(len(body)), **headers}.items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(body)

            do_GET = do_POST = _answer  # noqa: N815

            def log_message(self, *_: Any) -> None:
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def stub() -> Iterator[Callable[[list[tuple[int, dict[str, str], bytes]]], Stub]]:
    made: list[Stub] = []

    def make(script: list[tuple[int, dict[str, str], bytes]]) -> Stub:
        made.append(Stub(script))
        return made[-1]

    yield make
    for s in made:
        s.close()

