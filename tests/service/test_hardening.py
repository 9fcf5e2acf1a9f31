"""A shared server under attack (issue 28), seen from raw sockets and real clients on loopback: request
smuggling, slow uploads, big bodies, heavy plans, non-finite answers, the query's `model`, restarts."""

from __future__ import annotations

import time

import pytest

from tests.support.live import connect, read_until_closed

pytestmark = pytest.mark.integration

SMUGGLED = b"GET /readyz HTTP/1.1\r\nHost: test\r\n\r\n"


def _cl_te(body: bytes) -> bytes:
    return (b"POST /v1/encode HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\nTransfer-Encoding: chunked\r\n\r\n" % len(body)) + body


def test_content_length_with_transfer_encoding_is_refused_and_closed(server):
    sock = connect(server)
    sock.sendall(_cl_te(b"0\r\n\r\n" + SMUGGLED))  # CL frames the smuggled GET as body; TE ends at 0\r\n\r\n
    data, closed = read_until_closed(sock, 5)
    assert data.startswith(b"HTTP/1.1 400"), data[:200]
    assert data.count(b"HTTP/1.1") == 1, data  # one answer: the smuggled request is never served
    assert b"Transfer-Encoding" in data and closed is not None
    assert server.client.get("/readyz").status_code == 200


@pytest.mark.parametrize("head", [b"Content-Length: 4\r\nContent-Length: 5\r\n",
                                  b"Transfer-Encoding: gzip, chunked\r\n", b"Transfer-Encoding: identity\r\n"])
def test_ambiguous_framing_is_refused_and_closed(server, head):
    sock = connect(server)
    sock.sendall(b"POST /v1/encode HTTP/1.1\r\nHost: test\r\n" + head + b"\r\n{}\r\n" + SMUGGLED)
    data, closed = read_until_closed(sock, 5)
    assert data.startswith(b"HTTP/1.1 400") and data.count(b"HTTP/1.1") == 1, data[:300]
    assert closed is not None


# --- E: no NaN or Inf on the wire ----------------------------------------------------------------------------

def _finite_or_422(response, field):
    """Either an answer whose numbers are all finite (json has no NaN; null would break the schema) or a 422
    naming `field`."""
    if response.status_code == 200:
        assert "null" not in response.text and "NaN" not in response.text and "Infinity" not in response.text
        return False
    assert response.status_code == 422, response.text
    assert response.json()["error"]["field"] == field, response.text
    return True


def test_huge_actions_in_predict_get_a_422_not_nulls(server, b64):
    r = server.client.post("/v1/predict", json={"image": b64[0], "goal": b64[1], "actions": [[[1e25, -1e25]] * 3]})
    assert _finite_or_422(r, "actions")
    assert "finite" in r.json()["error"]["message"]


def test_huge_bounds_in_a_warm_started_plan_get_a_422_not_a_null_cost(server, b64):
    r = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "seed": 0, "horizon": 3,
                                             "warm_start": [[1e30, -1e30]] * 3,
                                             "bounds": {"low": [-1e30, -1e30], "high": [1e30, 1e30]}})
    assert _finite_or_422(r, "bounds")


def test_huge_actions_in_retrieve_get_a_422_not_a_null_score(server, b64):
    r = server.client.post("/v1/retrieve", json={"image": b64[0], "actions": [[3e38, 3e38]] * 2,
                                                 "candidates": b64[1:4], "k": 2})
    assert _finite_or_422(r, "actions")


def test_answers_refuse_non_finite_numbers():
    from cape_client.wire import PlanResponse
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="finite"):
        PlanResponse(actions=[[0.0]], plan=[[0.0]], cost=float("nan"), costs=[0.0], timing_ms={}, seed=0,
                     horizon=1, batch_size=1)


# --- F: ?model= is honoured or refused --------------------------------------------------------------------

def test_model_in_the_query_of_a_post_route_is_refused(server, b64):
    r = server.client.post("/v1/plan?model=arm", json={"image": b64[0], "goal": b64[1]})
    assert r.status_code == 400, r.text
    assert r.json()["error"]["field"] == "model" and "body's `model`" in r.json()["error"]["message"]


def test_model_twice_in_the_query_is_refused(server):
    r = server.client.get("/v1/info?model=default&model=other")
    assert r.status_code == 400 and "2 times" in r.json()["error"]["message"], r.text
    assert server.client.get("/v1/info?model=nope").status_code == 404  # read where the route reads it
    assert server.client.get("/v1/models?model=x").status_code == 400


# --- G: the SDK's defaults ride out a restart ------------------------------------------------------------

def test_the_default_retry_policy_waits_about_30_s_in_all():
    import httpx
    from cape_client.transport import DEFAULT_RETRY_FOR_S, RetryPolicy

    refused, policy = httpx.ConnectError("refused"), RetryPolicy()
    assert DEFAULT_RETRY_FOR_S == 30.0
    assert policy.delay(50, refused, elapsed_s=10.0) is not None  # no attempt count: the time budget decides
    assert policy.delay(50, refused, elapsed_s=29.99) is None
    assert RetryPolicy(retries=2).delay(2, refused) is None


def _serve(port: int, checkpoint, log):
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**{k: v for k, v in os.environ.items() if not k.startswith("CAPE_")}, "CAPE_THREADS": "1",
           "HF_HUB_OFFLINE": "1", "CAPE_CHECKPOINT": str(checkpoint)}
    cmd = [sys.executable, "-c", "import sys; from cape.cli import main; sys.exit(main())", "serve", "--port",
           str(port)]
    return subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2], env=env, stdout=log, stderr=log)


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM"])
def test_a_default_client_rides_out_a_restart(tiny_checkpoint, pusht_frames, tmp_path, how):
    """`cape serve` is killed and started again (what a restart policy does); a client with the SDK's defaults
    planning meanwhile gets its answers, never CapeConnectionError or 503 not_ready."""
    import signal
    import socket
    import time

    from cape_client import CapeClient

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = (tmp_path / "serve.log").open("wb")
    proc = _serve(port, tiny_checkpoint, log)
    try:
        with CapeClient(f"http://127.0.0.1:{port}") as client:
            client.wait_ready(60)
            client.plan(pusht_frames[0], pusht_frames[1], horizon=1, seed=0)
            proc.send_signal(getattr(signal, how))
            proc.wait(30)
            t0 = time.monotonic()
            proc = _serve(port, tiny_checkpoint, log)
            result = client.plan(pusht_frames[0], pusht_frames[1], horizon=1, seed=0)  # retried until ready
            print(f"\n{how}: answered {time.monotonic() - t0:.1f} s after the restart began")
        assert result.actions.shape == (1, 2)
    finally:
        proc.kill()
        proc.wait()


# --- A: slow uploads cannot lock out planning -----------------------------------------------------------

def test_slow_uploads_take_no_place_in_the_queue(make_server, b64):
    from tests.support.live import raw_request

    live = make_server(queue_size=4, body_timeout_s=20)
    uploads = [connect(live) for _ in range(3 * 4)]  # three times the queue, each with one body byte sent
    for sock in uploads:
        sock.sendall(raw_request("/v1/plan", b"{", content_length=10_000))
    time.sleep(1.0)  # every head has reached the app (admission runs on the head)
    try:
        r = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "seed": 0}, timeout=10)
        assert r.status_code == 200, r.text
        assert live.metric("cape_queue_rejected_total") == 0
    finally:
        for sock in uploads:
            sock.close()


# --- C: a body of millions of tiny numbers is refused before it is parsed --------------------------------

@pytest.mark.parametrize("path", ["/v1/predict", "/v1/plan"])
def test_a_body_of_many_tiny_numbers_is_refused_before_parsing(server, b64, path):
    import json

    rows = ",".join(["[0,0]"] * 80_000)  # 160,000 numbers in 0.5 MiB: within max_body_bytes, far beyond any need
    body = json.dumps({"image": b64[0], "goal": b64[1]})[:-1] + f', "warm_start": [{rows}]}}'
    t0 = time.monotonic()
    r = server.client.post(path, content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text[:300]
    assert r.json()["error"]["code"] == "too_many_values" and "max_samples" in r.json()["error"]["message"]
    assert time.monotonic() - t0 < 2


def test_a_form_part_of_many_tiny_numbers_is_refused(server, pngs):
    rows = ",".join(["[0,0]"] * 80_000)
    r = server.client.post("/v1/plan/form", files={"image": pngs[0], "goal": pngs[1]},
                           data={"warm_start": f"[{rows}]"})
    assert r.status_code == 413 and r.json()["error"]["field"] == "warm_start", r.text[:300]


def test_a_legal_body_still_passes_the_values_bound(server, b64):
    info = server.client.get("/v1/info").json()
    n, h, a = 256, info["horizon"], info["action_dim"]  # max_samples of the test limits
    r = server.client.post("/v1/predict", json={"image": b64[0], "actions": [[[0.5] * a] * h] * n})
    assert r.status_code == 200, r.text[:300]


# --- D: one client's heavy plans queue behind its own share ------------------------------------------------

class CostlyPlans:
    """Each plan batch also sleeps `s_per_unit` x its candidate steps: a plan's cost grows with its knobs, as a
    real model's does, without burning the CPU."""

    def __init__(self, live, s_per_unit: float) -> None:
        engine = live.worker.engine
        self._run, self.s_per_unit = engine.plan_batch, s_per_unit
        engine.plan_batch = self._runner

    def _runner(self, jobs):
        time.sleep(self.s_per_unit * sum(j.cfg.samples * (j.cfg.iterations + 1) * j.cfg.horizon for j in jobs))
        return self._run(jobs)


def _plan_async(url, key, body, out):
    import threading

    import httpx

    def go():
        t0 = time.monotonic()
        r = httpx.post(f"{url}/v1/plan", json=body, headers={"Authorization": f"Bearer {key}"}, timeout=60)
        out.append((key, r.status_code, time.monotonic() - t0, r.headers.get("retry-after")))

    thread = threading.Thread(target=go)
    thread.start()
    return thread


def test_a_heavy_client_is_held_to_its_share_and_a_light_one_is_answered_promptly(make_server, b64):
    live = make_server(api_keys=["heavy", "light"], client_share_s=5, request_timeout_s=20, refusal_delay_s=0.2)
    heavy = {"image": b64[0], "goal": b64[1], "samples": 256, "iterations": 10, "horizon": 2, "seed": 0}
    light = {"image": b64[0], "goal": b64[1], "samples": 8, "iterations": 1, "horizon": 2, "seed": 0}
    CostlyPlans(live, s_per_unit=2.0 / (256 * 11 * 2))  # a heavy plan: 2 s; a light one: 1 ms
    out: list = []
    _plan_async(live.url, "heavy", heavy, out).join()  # the server measures what a heavy plan costs
    before = live.metric("cape_overloaded_total")
    threads = [_plan_async(live.url, "heavy", heavy, out) for _ in range(8)]
    time.sleep(0.5)
    threads.append(_plan_async(live.url, "light", light, out))
    for t in threads:
        t.join()
    heavies = [o for o in out[1:] if o[0] == "heavy"]
    (_, light_status, light_s, _), = [o for o in out if o[0] == "light"]
    assert light_status == 200 and light_s < 4.0, out  # behind at most the heavy batch now running
    assert sum(o[1] == 200 for o in heavies) <= 3, out  # 2 s each against a 5 s share
    refused = [o for o in heavies if o[1] == 429]
    assert len(refused) >= 5 and all(o[3] and int(o[3]) >= 1 and o[2] < 2.0 for o in refused), out
    assert live.metric("cape_overloaded_total") - before == len(refused)


def test_a_plan_that_cannot_finish_in_time_is_refused_at_once(make_server, b64):
    live = make_server(api_keys=["a", "b"], request_timeout_s=3, refusal_delay_s=0.2, client_share_s=30)
    heavy = {"image": b64[0], "goal": b64[1], "samples": 256, "iterations": 10, "horizon": 2, "seed": 0}
    light = {**heavy, "samples": 8, "iterations": 1}
    CostlyPlans(live, s_per_unit=2.0 / (256 * 11 * 2))
    out: list = []
    for body in (heavy, light, light):  # the typical plan is light: only the knobs tell the heavy one apart
        _plan_async(live.url, "a", body, out).join()
    first = _plan_async(live.url, "a", heavy, out)
    time.sleep(0.3)
    _plan_async(live.url, "b", heavy, out).join()  # 2 s running ahead + its own 2 s > its 3 s deadline
    first.join()
    assert [o[1] for o in out] == [200, 200, 200, 503, 200], out
    assert out[3][2] < 1.5 and out[3][3] is not None, out  # at once, with Retry-After; not a 504 at 3 s
