"""Load is shed before the work: admission (queue depth, and the estimated wait against the request's
deadline) is checked before the body is read, and refusals carry a Retry-After from the estimate."""

from __future__ import annotations

import json
import threading
import time

import httpx
import pytest

from tests.support.live import LiveServer, WorkerHold, connect, raw_request, read_response

pytestmark = pytest.mark.integration

CHEAP = {"samples": 16, "iterations": 2, "elites": 4}


def _plan(live: LiveServer, b64: list[str], out: list[httpx.Response]) -> threading.Thread:
    def send() -> None:
        with httpx.Client(base_url=live.url, timeout=60) as c:
            out.append(c.post("/v1/plan", json={"image": b64[0], "goal": b64[1], **CHEAP}))

    t = threading.Thread(target=send)
    t.start()
    return t


def _until(check, timeout: float = 20) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline
        time.sleep(0.02)


def _head_only(live: LiveServer) -> tuple[bytes, float]:
    """A plan request whose promised 100 kB body never comes: only an answer made before the body arrives."""
    s = connect(live)
    s.sendall(raw_request("/v1/plan", b"", content_length=100_000))
    data, seconds = read_response(s, 5)
    s.close()
    assert seconds is not None, f"no answer without the body: {data[:200]!r}"
    return data, seconds


def test_a_full_queue_is_refused_before_the_body_is_read(make_server, b64):
    live = make_server(max_batch=1, max_wait_ms=0, queue_size=2, refusal_delay_s=0)
    hold = WorkerHold(live)
    hold.hold()
    answers: list[httpx.Response] = []
    threads = [_plan(live, b64, answers)]
    _until(lambda: hold.started == 1)  # running, held
    threads += [_plan(live, b64, answers) for _ in range(2)]
    _until(lambda: len(live.worker._queue) == 2)
    data, seconds = _head_only(live)
    assert data.startswith(b"HTTP/1.1 503") and b'"queue_full"' in data and b"retry-after: " in data, data[:300]
    assert seconds < 1.5
    hold.release()
    for t in threads:
        t.join()
    assert [r.status_code for r in answers] == [200, 200, 200]
    assert live.metric("cape_queue_rejected_total") == 1


def test_a_wait_beyond_the_deadline_is_refused_early_with_retry_after_from_the_estimate(make_server, b64):
    live = make_server(max_batch=1, max_wait_ms=0, queue_size=32, request_timeout_s=3, refusal_delay_s=0)
    hold = WorkerHold(live, delay_s=0.5)  # each plan costs ~0.5 s: the deadline holds about six
    first = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], **CHEAP})
    assert first.status_code == 200  # a lone request within its deadline is admitted
    hold.hold()
    answers: list[httpx.Response] = []
    threads = []
    for n in range(1, 13):  # one at a time, each queued (or refused) before the next
        threads.append(_plan(live, b64, answers))
        _until(lambda n=n: len(answers) + live.worker._arriving + len(live.worker._queue) + hold.started - 1 >= n)
    refused = [r for r in answers if r.status_code == 503]
    assert 5 <= len(refused) <= 10, [r.status_code for r in answers]
    assert {r.json()["error"]["code"] for r in refused} == {"overloaded"}
    assert all(int(r.headers["retry-after"]) >= 2 for r in refused), [r.headers["retry-after"] for r in refused]
    data, seconds = _head_only(live)  # refused without its body
    assert data.startswith(b"HTTP/1.1 503") and b'"overloaded"' in data and seconds < 1.5, data[:300]
    assert live.metric("cape_overloaded_total") == len(refused) + 1
    hold.delay_s = 0
    hold.release()
    for t in threads:
        t.join()
    assert all(r.status_code in (200, 503) for r in answers), [r.status_code for r in answers]


def _full_queue(make_server, b64, queue_size: int, refusal_delay_s: float) -> tuple:
    """A server whose worker holds one plan (~1 s each once released) and whose queue is full behind it."""
    live = make_server(max_batch=1, max_wait_ms=0, queue_size=queue_size, request_timeout_s=30,
                       refusal_delay_s=refusal_delay_s)
    hold = WorkerHold(live, delay_s=1.0)
    assert live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], **CHEAP}).status_code == 200
    hold.hold()
    answers: list[httpx.Response] = []
    threads = [_plan(live, b64, answers)]
    _until(lambda: hold.started == 2)  # running, held
    threads += [_plan(live, b64, answers) for _ in range(queue_size)]
    _until(lambda: len(live.worker._queue) == queue_size)
    return live, hold, answers, threads


def test_retry_after_counts_the_work_ahead(make_server, b64):
    live, hold, answers, threads = _full_queue(make_server, b64, 4, 0)  # four queued: full
    data, _ = _head_only(live)
    head = data.split(b"\r\n\r\n")[0].decode().lower()
    retry = int(head.split("retry-after: ")[1].split("\r\n")[0])
    assert b'"queue_full"' in data and 4 <= retry <= 7, head  # four queued plans of ~1 s, and the running one
    hold.delay_s = 0
    hold.release()
    for t in threads:
        t.join()
    assert [r.status_code for r in answers] == [200] * 5


def test_refusals_are_paced_and_their_retry_after_is_the_rest_of_the_wait(make_server, b64):
    live, hold, answers, threads = _full_queue(make_server, b64, 1, 0.5)  # one queued: the queue is full
    s = connect(live)
    request = raw_request("/v1/plan", json.dumps({"image": b64[0], "goal": b64[1], **CHEAP}).encode())
    t0, refused = time.monotonic(), []
    while time.monotonic() - t0 < 2.0:  # a client that ignores Retry-After and retries at once
        s.sendall(request)
        data, _ = read_response(s, 5)
        refused.append(data)
    s.close()
    assert all(d.startswith(b"HTTP/1.1 503") for d in refused)
    assert len(refused) <= 5, f"{len(refused)} refusals in 2 s: not paced by refusal_delay_s=0.5"
    retry = int(refused[0].split(b"retry-after: ")[1].split(b"\r\n")[0])
    # ~2 s of work ahead (the running plan and the queued one), less what the running plan has done (up to ~1 s
    # on a slow machine before the first refusal) and the 0.5 s delay: 1 or 2, never 3 (the delay not counted)
    assert retry in (1, 2), refused[0][:300]
    hold.delay_s = 0
    hold.release()
    for t in threads:
        t.join()
    assert [r.status_code for r in answers] == [200, 200]
