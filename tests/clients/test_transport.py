"""Retries, backoff, Retry-After and timeouts: against late real servers, a silent socket and a scripted stub."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from typing import Any

import httpx
import numpy as np
import pytest
from cape_client import AsyncCapeClient, CapeAPIError, CapeClient, CapeConnectionError, CapeTimeoutError
from cape_client.transport import RetryPolicy, retry_after

from cape import load_checkpoint

pytestmark = pytest.mark.integration

INFO = {"encoder": "conv", "image_size": 16, "action_dim": 2, "action_names": ["dx", "dy"], "horizon": 4,
        "checkpoint_sha256": "0" * 64}
UNAVAILABLE = json.dumps({"error": {"code": "queue_full", "message": "the queue is full", "field": None}}).encode()


def free_url() -> str:
    """A loopback port nobody listens on (bound and released: connections to it are refused)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}"


def test_client_retries_until_a_late_server_starts(make_server, frames) -> None:
    """The client goes first; the server starts 1.5 s later and the plan still succeeds."""
    live = make_server()
    timer = threading.Timer(1.5, live.start, kwargs={"wait_ready": False})
    timer.start()
    t0 = time.monotonic()
    try:
        with CapeClient(live.url, retries=12, backoff=0.1, max_backoff=0.5) as client:
            result = client.plan(frames[0], frames[1], horizon=2, seed=0)
    finally:
        timer.join()
    assert result.actions.shape == (2, 2)
    assert time.monotonic() - t0 >= 1.5


def test_client_waits_through_loading_503(make_server, frames, tiny_checkpoint) -> None:
    """While the model loads, /v1 answers 503 with Retry-After; the client honours it and gets its plan."""
    def slow_loader(settings: Any):
        time.sleep(1.2)
        return load_checkpoint(settings.checkpoint)

    live = make_server(loader=slow_loader).start(wait_ready=False)
    with CapeClient(live.url, retries=0) as impatient, pytest.raises(CapeAPIError) as info:
        impatient.info()
    assert (info.value.status, info.value.code) == (503, "not_ready")
    with CapeClient(live.url, retries=5) as client:
        assert client.plan(frames[0], frames[1], horizon=1).actions.shape == (1, 2)


def test_connection_errors_are_bounded() -> None:
    t0 = time.monotonic()
    with CapeClient(free_url(), retries=3, backoff=0.05, max_backoff=0.1) as client, \
            pytest.raises(CapeConnectionError, match="after 4 attempt"):
        client.info()
    assert time.monotonic() - t0 < 5


def test_timeout_against_a_server_that_never_answers(silent_url: str) -> None:
    t0 = time.monotonic()
    with CapeClient(silent_url, timeout=0.3, retries=3) as client, pytest.raises(CapeTimeoutError):
        client.plan(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.uint8))
    assert time.monotonic() - t0 < 2  # a read timeout is not retried: the caller's deadline has passed


def test_async_timeout(silent_url: str) -> None:
    async def main() -> None:
        async with AsyncCapeClient(silent_url, timeout=0.3) as client:
            await client.info()

    with pytest.raises(CapeTimeoutError):
        asyncio.run(main())


def test_retry_after_is_honoured(stub) -> None:
    s = stub([(503, {"Retry-After": "0.4"}, UNAVAILABLE), (503, {"Retry-After": "0.4"}, UNAVAILABLE),
              (200, {"content-type": "application/json"}, json.dumps(INFO).encode())])
    with CapeClient(s.url, retries=3, backoff=0.0) as client:
        assert client.info().action_dim == 2
    gaps = np.diff(s.times)
    assert len(s.times) == 3 and np.all(gaps >= 0.38), gaps


def test_retries_exhausted_on_503_raise_the_server_error(stub) -> None:
    s = stub([(503, {"Retry-After": "0"}, UNAVAILABLE)] * 3)
    with CapeClient(s.url, retries=2) as client, pytest.raises(CapeAPIError) as info:
        client.info()
    assert (info.value.status, info.value.code, info.value.message) == (503, "queue_full", "the queue is full")
    assert len(s.times) == 3


def test_client_errors_are_not_retried(stub) -> None:
    body = json.dumps({"error": {"code": "invalid_request", "message": "x", "field": "samples"}}).encode()
    s = stub([(422, {}, body)] * 3)
    with CapeClient(s.url, retries=3) as client, pytest.raises(CapeAPIError) as info:
        client.info()
    assert info.value.field == "samples" and len(s.times) == 1


def test_non_json_error_keeps_the_text(stub) -> None:
    s = stub([(502, {"content-type": "text/html"}, b"<html>bad gateway</html>")])
    with CapeClient(s.url, retries=0) as client, pytest.raises(CapeAPIError) as info:
        client.info()
    assert (info.value.status, info.value.code) == (502, "http_502") and "bad gateway" in info.value.message


def test_async_retries_until_a_late_server_starts(make_server, frames) -> None:
    live = make_server()

    async def main() -> np.ndarray:
        async with AsyncCapeClient(live.url, retries=12, backoff=0.1, max_backoff=0.5) as client:
            return (await client.plan(frames[0], frames[1], horizon=2, seed=0)).actions

    timer = threading.Timer(1.0, live.start, kwargs={"wait_ready": False})
    timer.start()
    try:
        assert asyncio.run(main()).shape == (2, 2)
    finally:
        timer.join()


@pytest.mark.parametrize(("value", "expected"), [("3", 3.0), ("0.5", 0.5), ("-2", 0.0), ("soon", None),
                                                 (None, None)])
def test_retry_after_parsing(value: str | None, expected: float | None) -> None:
    headers = {} if value is None else {"Retry-After": value}
    assert retry_after(httpx.Response(503, headers=headers)) == expected


def test_retry_after_http_date() -> None:
    from email.utils import formatdate

    after = retry_after(httpx.Response(503, headers={"Retry-After": formatdate(time.time() + 30, usegmt=True)}))
    assert after is not None and 25 < after <= 31


def test_backoff_grows_and_is_capped() -> None:
    policy = RetryPolicy(retries=10, backoff=0.1, max_backoff=0.5)
    refused = httpx.ConnectError("refused")
    delays = [policy.delay(a, refused) for a in range(6)]
    assert all(d is not None and 0.05 <= d <= 0.5 for d in delays)
    assert delays[0] <= 0.1 and delays[5] >= 0.25
    assert policy.delay(10, refused) is None  # bounded
    assert policy.delay(0, httpx.ReadTimeout("slow")) is None
    assert policy.delay(0, httpx.Response(500)) is None
    patient = RetryPolicy(retry_for=120)
    assert patient.delay(0, httpx.Response(503, headers={"Retry-After": "999"})) == patient.max_retry_after
    # A wait that would end past the call's retry_for (30 s by default) is not taken: the error is raised now.
    assert policy.delay(0, httpx.Response(503, headers={"Retry-After": "999"})) is None
