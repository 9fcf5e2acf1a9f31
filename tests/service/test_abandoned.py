"""Abandoned work: a client that hangs up gets no job run for it, and a hang-up mid-body is a client
disconnect (status 499 in /metrics, no traceback in the log), not a 500."""

from __future__ import annotations

import json
import logging
import time

import pytest

from tests.support.live import LiveServer, WorkerHold, connect, raw_request

pytestmark = pytest.mark.integration

CHEAP = {"samples": 16, "iterations": 2, "elites": 4}


def _answered(live: LiveServer, endpoint: str, n: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while live.metric("cape_requests_total", endpoint=endpoint) < n:
        assert time.monotonic() < deadline, f"{endpoint}: fewer than {n} requests answered"
        time.sleep(0.05)


def test_clients_that_hang_up_after_50_ms_get_no_plans_computed(make_server, b64):
    live = make_server(max_batch=1, max_wait_ms=0, queue_size=64)
    hold = WorkerHold(live, delay_s=0.25)  # every plan costs >= 0.25 s: 20 of them would take 5 s
    socks = []
    for i in range(20):
        s = connect(live)
        s.sendall(raw_request("/v1/plan", json.dumps({"image": b64[i % 9], "goal": b64[9], **CHEAP}).encode()))
        socks.append(s)
    time.sleep(0.05)
    for s in socks:
        s.close()
    _answered(live, "/v1/plan", 20)
    assert live.metric("cape_plans_total") <= 3, "plans were computed for clients that had hung up"
    assert hold.started <= 3
    assert live.metric("cape_abandoned_total") >= 15
    assert live.metric("cape_requests_total", endpoint="/v1/plan", status="499") >= 17
    assert live.metric("cape_queue_depth") == 0 and live.worker._arriving == 0
    ok = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], **CHEAP})
    assert ok.status_code == 200, ok.text


def test_queued_jobs_of_clients_that_hung_up_leave_the_queue_unrun(make_server, b64):
    live = make_server(max_batch=1, max_wait_ms=0, queue_size=16)
    hold = WorkerHold(live)
    hold.hold()
    socks = []
    for i in range(12):
        s = connect(live)
        s.sendall(raw_request("/v1/plan", json.dumps({"image": b64[i % 9], "goal": b64[9], **CHEAP}).encode()))
        socks.append(s)
    deadline = time.monotonic() + 20
    while len(live.worker._queue) < 11:  # one job is running (held), the others wait in the queue
        assert time.monotonic() < deadline, "the jobs never queued"
        time.sleep(0.02)
    for s in socks:
        s.close()
    deadline = time.monotonic() + 10
    while live.metric("cape_queue_depth") > 0:  # withdrawn at once: the worker is still held
        assert time.monotonic() < deadline, "dead jobs stayed in the queue"
        time.sleep(0.02)
    hold.release()
    _answered(live, "/v1/plan", 12)
    assert hold.started == 1 and live.metric("cape_abandoned_total") == 11


@pytest.mark.parametrize("path", ["/v1/plan", "/v1/encode", "/v1/predict", "/v1/retrieve"])
def test_a_hang_up_mid_body_is_a_client_disconnect_without_traceback(server, path, caplog):
    caplog.set_level(logging.INFO)
    before = server.metric("cape_requests_total", endpoint=path, status="499")
    s = connect(server)
    s.sendall(raw_request(path, b'{"image": "' + b"A" * 100, content_length=50_000))
    time.sleep(0.1)
    s.close()
    deadline = time.monotonic() + 10
    while server.metric("cape_requests_total", endpoint=path, status="499") < before + 1:
        assert time.monotonic() < deadline, "the hang-up was not counted as status 499"
        time.sleep(0.05)
    assert server.metric("cape_requests_total", status="500") == 0
    assert server.metric("cape_requests_total", endpoint=path, status="400") == 0
    assert not [r for r in caplog.records if r.exc_info], "a client hang-up logged a traceback"
