"""Fixtures for the service tests: a tiny checkpoint, real PushT frames, and REAL uvicorn servers on loopback.

Servers run in a thread of the test process on a socket bound to port 0 (no free-port race), with
settings from init arguments only, so a developer's CAPE_* environment cannot change what is tested.
"""

from __future__ import annotations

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
from prometheus_client.parser import text_string_to_metric_families

from cape import CapeConfig, CapeModel, save_checkpoint
from service import Settings, create_app
from service.images import encode_png, to_b64
from service.worker import Loader

MiB = 1024 * 1024


class IsolatedSettings(Settings):
    """Settings from init arguments only (no environment, no .env)."""

    @classmethod
    def settings_customise_sources(cls, settings_cls: Any, init_settings: Any, *_: Any, **__: Any) -> tuple:
        return (init_settings,)


def server_settings(checkpoint: Path, **overrides: Any) -> Settings:
    """Small limits so every limit can be hit cheaply; one torch thread (the CPU is shared)."""
    base: dict[str, Any] = {
        "checkpoint": checkpoint, "threads": 1, "max_batch": 8, "max_wait_ms": 20, "queue_size": 16,
        "request_timeout_s": 60, "max_body_bytes": 1 * MiB, "max_image_bytes": 256 * 1024,
        "max_image_pixels": 512 * 512, "max_samples": 256, "max_iterations": 10, "max_candidates": 8,
        "max_images": 4, "default_samples": 32, "default_iterations": 3, "default_elites": 8}
    return IsolatedSettings(**{**base, **overrides})




class LiveServer:
    """uvicorn serving `create_app(settings)` on 127.0.0.1 in a background thread."""

    def __init__(self, settings: Settings, loader: Loader | None = None) -> None:
        import socket

        self.app = create_app(settings, loader=loader)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))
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
        _until(lambda: self.server.started, timeout, "uvicorn did not start")
        if wait_ready:
            _until(lambda: self.client.get("/readyz").status_code == 200, timeout, "server never became ready")
        return self

    def stop(self) -> None:
        self.client.close()
        self.server.should_exit = True
        self.thread.join(20)

    def metric(self, name: str, **labels: str) -> float:
        """Sum of the samples called `name` whose labels include `labels`."""
        text = self.client.get("/metrics").text
        return sum(s.value for fam in text_string_to_metric_families(text) for s in fam.samples
                   if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()))


def _until(check: Callable[[], bool], timeout: float, message: str) -> None:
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
def pusht_frames() -> list[np.ndarray]:
    """Ten real 96 px PushT frames: a reset, then the pusher moving (frame 0 = start, later ones = goals)."""
    from cape.sim.pusht import PushTSim

    sim = PushTSim(image_size=96)
    sim.reset(np.random.default_rng(0))
    frames = [sim.render()]
    for i in range(9):
        sim.step(np.array([25.0, 10.0 * (i % 3 - 1)]))
        frames.append(sim.render())
    return frames


@pytest.fixture(scope="session")
def pngs(pusht_frames: list[np.ndarray]) -> list[bytes]:
    return [encode_png(f) for f in pusht_frames]


@pytest.fixture(scope="session")
def b64(pngs: list[bytes]) -> list[str]:
    return [to_b64(p) for p in pngs]


@pytest.fixture(scope="session")
def server(tiny_checkpoint: Path) -> Iterator[LiveServer]:
    """The shared open server (no API keys) with the small test limits."""
    live = LiveServer(server_settings(tiny_checkpoint)).start()
    yield live
    live.stop()


@pytest.fixture
def make_server(tiny_checkpoint: Path) -> Iterator[Callable[..., LiveServer]]:
    """Start extra servers with other settings; all are stopped after the test."""
    started: list[LiveServer] = []

    def make(loader: Loader | None = None, wait_ready: bool = True, **overrides: Any) -> LiveServer:
        live = LiveServer(server_settings(tiny_checkpoint, **overrides), loader)
        started.append(live)
        return live.start(wait_ready=wait_ready)

    yield make
    for live in started:
        live.stop()
