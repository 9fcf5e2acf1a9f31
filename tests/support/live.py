"""A REAL uvicorn server on loopback for tests, and settings isolated from the developer's environment.

The server runs in a thread of the test process on a socket bound to port 0 before it starts (no free-port
race), so a client can be pointed at a server that starts later: until uvicorn listens, connections are refused.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import uvicorn
from prometheus_client.parser import text_string_to_metric_families

from cape import CapeConfig, CapeModel, save_checkpoint
from cape.dtype import DtypeRequest
from service import Settings, create_app


class IsolatedSettings(Settings):
    """Settings from init arguments only (no environment, no .env): CAPE_* variables cannot change a test."""

    # fp32 unless a test asks: the server's auto default would pick bf16 on AMX machines and fp32 elsewhere,
    # so the same test would check different numbers on different CPUs.
    dtype: DtypeRequest = "fp32"

    @classmethod
    def settings_customise_sources(cls, settings_cls: Any, init_settings: Any, *_: Any, **__: Any) -> tuple:
        return (init_settings,)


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
        self.client = httpx.Client(base_url=self.url, timeout=60)

    @property
    def worker(self) -> Any:
        return self.app.state.worker

    def start(self, wait_ready: bool = True, timeout: float = 60) -> LiveServer:
        self.thread.start()
        until(lambda: self.server.started, timeout, "uvicorn did not start")
        if wait_ready:
            until(lambda: self.client.get("/readyz").status_code == 200, timeout, "server never became ready")
        return self

    def stop(self) -> None:
        self.client.close()
        if self.thread.is_alive():
            self.server.should_exit = True
            self.thread.join(20)
        self.sock.close()

    def metric(self, name: str, **labels: str) -> float:
        """Sum of the samples called `name` whose labels include `labels`."""
        text = self.client.get("/metrics").text
        return sum(s.value for fam in text_string_to_metric_families(text) for s in fam.samples
                   if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()))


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


def tiny_checkpoint_at(path: Path) -> Path:
    import torch

    torch.manual_seed(0)
    return save_checkpoint(CapeModel(CapeConfig.preset("tiny")), path)
