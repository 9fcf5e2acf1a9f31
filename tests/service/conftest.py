"""Fixtures for the service tests: a tiny checkpoint, real PushT frames, and REAL uvicorn servers on loopback.

Servers run in a thread of the test process on a socket bound to port 0 (no free-port race), with
settings from init arguments only, so a developer's CAPE_* environment cannot change what is tested.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service import Settings
from service.worker import Loader
from tests.support.live import IsolatedSettings, LiveServer, tiny_checkpoint_at
from tests.support.pngs import encode_png, to_b64

MiB = 1024 * 1024


# Small limits so every limit can be hit cheaply; one torch thread (the CPU is shared).
_TEST_LIMITS: dict[str, Any] = {
    "threads": 1, "max_batch": 8, "max_wait_ms": 20, "queue_size": 16,
    "request_timeout_s": 60, "max_body_bytes": 1 * MiB, "max_image_bytes": 256 * 1024,
    "max_image_pixels": 512 * 512, "max_samples": 256, "max_iterations": 10, "max_candidates": 8,
    "max_images": 4, "default_samples": 32, "default_iterations": 3, "default_elites": 8,
    # Every test client shares one address, and a loaded CPU inflates the estimated cost of slow plans: only
    # the fairness tests, which set their own, test the share (CAPE_CLIENT_SHARE_S).
    "client_share_s": 600}


def server_settings(checkpoint: Path, **overrides: Any) -> Settings:
    """The test limits, serving one checkpoint (CAPE_CHECKPOINT)."""
    return IsolatedSettings(**{"checkpoint": checkpoint, **_TEST_LIMITS, **overrides})


def models_settings(checkpoints: dict[str, Path], **overrides: Any) -> Settings:
    """The test limits, serving several checkpoints by name (CAPE_CHECKPOINTS), the first the default."""
    return IsolatedSettings(**{"checkpoints": checkpoints, **_TEST_LIMITS, **overrides})




@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint_at(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors")


@pytest.fixture(scope="session")
def pusht_frames() -> list[np.ndarray]:
    """Ten real 96 px PushT frames: a reset, then the pusher moving (frame 0 = start, later ones = goals)."""
    from cape_sims.pusht import PushTSim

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
