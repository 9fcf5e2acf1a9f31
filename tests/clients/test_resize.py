"""The SDK resizes frames to the model's frame size before it sends them (issue 26): what a 1080p camera frame
costs the wire and the round trip, resized or not, PNG or JPEG.

    PYTHONPATH=. python tests/clients/test_resize.py   # the figures of docs/service.md, from the repository root
"""

from __future__ import annotations

import base64
import dataclasses
import io
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from cape_client import CapeClient
from PIL import Image

from cape.envs.pusht import SPEC
from tests.clients.conftest import server_settings
from tests.support.live import LiveServer, tiny_checkpoint_at

pytestmark = pytest.mark.integration
FRAME = (96, 96)  # (height, width) of PushT's training frames


def camera_frame(rng_seed: int = 0) -> np.ndarray:
    """A 1080p frame: a smooth scene with sensor noise, as a camera gives (incompressible enough to be honest)."""
    rng = np.random.default_rng(rng_seed)
    y, x = np.mgrid[0:1080, 0:1920]
    scene = np.stack([(x / 8) % 256, (y / 5) % 256, ((x + y) / 11) % 256], -1)
    return np.clip(scene + rng.normal(0, 2, scene.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def contract_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A tiny model that records PushT's action contract: 96 x 96 training frames."""
    contract = dataclasses.replace(SPEC.contract(), frame_size=FRAME)
    ckpt = tiny_checkpoint_at(tmp_path_factory.mktemp("c") / "t.safetensors", contract)
    live = LiveServer(server_settings(ckpt)).start()
    yield live
    live.stop()


def _sent_sizes(client: CapeClient, frame: np.ndarray) -> tuple[int, tuple[int, int]]:
    """(bytes, (width, height)) of `frame` as the client would send it now."""
    raw = base64.b64decode(client.encoder(frame, "image"))
    return len(raw), Image.open(io.BytesIO(raw)).size


def test_frames_are_resized_to_the_models_frame_size_before_sending(contract_server) -> None:
    frame = camera_frame()
    with CapeClient(contract_server.url, retries=0) as client:
        assert _sent_sizes(client, frame)[1] == (1920, 1080)  # nothing known before the first call
        plan = client.plan(frame, frame, horizon=2, seed=0)
        assert client.encoder.size == FRAME
        small, size = _sent_sizes(client, frame)
        assert size == (96, 96) and small < 40_000
    with CapeClient(contract_server.url, retries=0, resize=False) as raw:
        same = raw.plan(frame, frame, horizon=2, seed=0)
        assert _sent_sizes(raw, frame)[1] == (1920, 1080) and raw.encoder.size is None
    assert plan.actions.shape == same.actions.shape == (2, 2)


def test_small_frames_and_wire_files_travel_untouched(contract_server, frames) -> None:
    with CapeClient(contract_server.url, retries=0) as client:
        client.plan(frames[0], frames[1], horizon=1, seed=0)
        png = io.BytesIO()
        Image.fromarray(frames[0]).save(png, format="PNG")
        assert base64.b64decode(client.encoder(png.getvalue(), "image")) == png.getvalue()  # 96 px: as is


def measure(url: str, repeats: int = 5) -> list[tuple[str, int, float]]:
    """(variant, bytes sent per frame, median ms per plan end to end) for a 1080p frame on the server at `url`."""
    frame, out = camera_frame(), []
    for name, kwargs in (("PNG, as is", {"resize": False}), ("JPEG q90, as is", {"resize": False,
                                                                               "image_format": "jpeg"}),
                         ("PNG, resized", {}), ("JPEG q90, resized", {"image_format": "jpeg"})):
        with CapeClient(url, **kwargs) as client:
            client.plan(frame, frame, seed=0)  # learns the frame size; warms the goal cache
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                client.plan(frame, frame, seed=0)
                times.append(1000 * (time.perf_counter() - t0))
            out.append((name, _sent_sizes(client, frame)[0], float(np.median(times))))
    return out


def main() -> None:
    from cape import BUNDLED_MODELS
    from tests.support.live import IsolatedSettings

    live = LiveServer(IsolatedSettings(checkpoint=Path(BUNDLED_MODELS["pusht"]), threads=1, dtype="auto",
                                       access_log=False)).start()
    try:
        for name, size, ms in measure(live.url):
            print(f"{name}: {size:,} bytes per frame, {ms:.0f} ms per plan (client, end to end)")
    finally:
        live.stop()


if __name__ == "__main__":
    main()
