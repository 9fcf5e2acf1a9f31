"""Back-pressure: a full queue answers 503 with Retry-After; a request past its deadline answers 504."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.support.live import WorkerHold

pytestmark = pytest.mark.integration

SLOW = {"samples": 2000, "iterations": 40, "elites": 10}  # ~1 s per plan on the tiny model, one thread


def _fire(url: str, bodies: list[dict]) -> list[httpx.Response]:
    def send(body: dict) -> httpx.Response:
        with httpx.Client(base_url=url, timeout=60) as c:
            return c.post("/v1/plan", json=body)

    with ThreadPoolExecutor(len(bodies)) as pool:
        return list(pool.map(send, bodies))


def test_full_queue_answers_503_with_retry_after(make_server, b64):
    live = make_server(max_batch=1, max_wait_ms=0, queue_size=1, max_samples=2000, max_iterations=40)
    bodies = [{"image": b64[i], "goal": b64[9], "seed": i, **SLOW} for i in range(6)]
    results = _fire(live.url, bodies)
    statuses = sorted(r.status_code for r in results)
    assert 200 in statuses and 503 in statuses, statuses
    refused = [r for r in results if r.status_code == 503]
    # Retry-After: the estimated seconds of the work ahead (service.worker), at least 1
    assert all(int(r.headers["retry-after"]) >= 1 and r.json()["error"]["code"] == "queue_full" for r in refused)
    assert live.metric("cape_queue_rejected_total") == len(refused)
    # Still serving once the queue drains.
    ok = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "samples": 16, "iterations": 2,
                                            "elites": 4})
    assert ok.status_code == 200


def test_a_plan_estimated_past_its_deadline_is_refused_at_once(make_server, b64):
    live = make_server(request_timeout_s=0.1, max_samples=2000, max_iterations=40, refusal_delay_s=0)
    r = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], **SLOW})  # the knobs tell its cost
    assert r.status_code == 503 and r.json()["error"]["code"] == "overloaded", r.text
    assert "exceed its deadline" in r.json()["error"]["message"] and r.headers["retry-after"]


def test_deadline_answers_504(make_server, b64):
    live = make_server(request_timeout_s=0.5)
    WorkerHold(live, delay_s=1.0)  # slower than any estimate says: the deadline passes while it runs
    r = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "samples": 8, "iterations": 1})
    assert r.status_code == 504, r.text
    assert r.json()["error"]["code"] == "timeout" and "request_timeout_s=0.5" in r.json()["error"]["message"]
    assert live.metric("cape_request_timeouts_total") >= 1
