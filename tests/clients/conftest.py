"""Fixtures for the client tests: a tiny checkpoint, PushT frames, REAL uvicorn servers on loopback, and two
misbehaving peers (a socket that never answers, a scripted HTTP stub).

Servers come from tests/support/live.py, shared with the service tests.
"""

from __future__ import annotations

import http.server
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cape import CapeModel
from service import Settings
from tests.support.live import IsolatedSettings, LiveServer, tiny_checkpoint_at


def server_settings(checkpoint: Path, **overrides: Any) -> Settings:
    """Small CEM defaults so every plan is cheap; one torch thread."""
    base: dict[str, Any] = {
        "checkpoint": checkpoint, "threads": 1, "max_wait_ms": 5, "request_timeout_s": 60, "default_samples": 32,
        "default_iterations": 3, "default_elites": 8, "access_log": False, "max_samples": 256, "max_candidates": 8}
    return IsolatedSettings(**{**base, **overrides})


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint_at(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")


@pytest.fixture(scope="session")
def frames() -> list[np.ndarray]:
    """Four real 96 px PushT frames: a reset, then the pusher moving (0 = start, the others goals)."""
    from cape_sims.pusht import PushTSim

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

