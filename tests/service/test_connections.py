"""Connection limits (service.connections): header size, head/body/idle timeouts and the connection cap,
seen from raw sockets on loopback — what a slowloris attacker or a flood of idle sockets would do."""

from __future__ import annotations

import socket
import time

import httpx
import pytest

from tests.support.live import connect, raw_request, read_until_closed

pytestmark = pytest.mark.integration

FAST = {"header_timeout_s": 1.0, "body_timeout_s": 1.0, "keep_alive_s": 0.5}
HEAD = b"GET /readyz HTTP/1.1\r\nHost: test\r\n"


@pytest.fixture
def quick(make_server):
    """A server whose connection timeouts are a second or less."""
    return make_server(max_header_bytes=4096, **FAST)


def test_headers_above_the_limit_get_431_and_are_closed(quick):
    sock = connect(quick)
    sock.sendall(HEAD + b"X-Big: " + b"a" * 10_000 + b"\r\n\r\n")
    data, closed = read_until_closed(sock, 5)
    assert data.startswith(b"HTTP/1.1 431"), data[:200]
    assert b"header_too_large" in data and b"max_header_bytes=4096" in data
    assert closed is not None
    assert quick.client.get("/readyz").status_code == 200  # headers within the limit still pass
    assert quick.client.get("/readyz", headers={"X-Small": "a" * 3000}).status_code == 200


def test_a_silent_connection_is_closed_after_the_idle_timeout(quick):
    sock = connect(quick)
    data, closed = read_until_closed(sock, 5)
    assert data == b"" and closed is not None and 0.3 < closed < 2.0, closed


def test_a_trickled_head_is_closed_after_the_header_timeout(quick):
    sock = connect(quick)
    sock.sendall(HEAD)
    t0 = time.monotonic()
    with pytest.raises(OSError):  # one header byte every 0.1 s: each resets no timer, the head's deadline holds
        for _ in range(60):
            sock.sendall(b"X")
            time.sleep(0.1)
    assert 0.8 < time.monotonic() - t0 < 3.0


def test_a_trickled_body_is_closed_after_the_body_timeout_and_counted_as_a_disconnect(quick):
    sock = connect(quick)
    sock.sendall(b"POST /v1/encode HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
                 b"Content-Length: 1000\r\n\r\n{")
    t0 = time.monotonic()
    with pytest.raises(OSError):
        for _ in range(60):
            sock.sendall(b" ")
            time.sleep(0.1)
    assert 0.8 < time.monotonic() - t0 < 3.0
    deadline = time.monotonic() + 5
    while quick.metric("cape_requests_total", endpoint="/v1/encode", status="499") < 1:
        assert time.monotonic() < deadline, "the late body was not counted as a client disconnect"
        time.sleep(0.05)
    assert quick.metric("cape_requests_total", status="500") == 0


def test_keep_alive_connection_is_closed_when_idle_after_an_answer(quick):
    sock = connect(quick)
    sock.sendall(HEAD + b"\r\n")
    data, closed = read_until_closed(sock, 5)
    assert data.startswith(b"HTTP/1.1 200") and closed is not None and closed < 2.5


def test_idle_sockets_beyond_the_cap_make_room_and_readyz_stays_reachable(make_server):
    live = make_server(max_connections=8, keep_alive_s=60, header_timeout_s=60)
    idle = [connect(live) for _ in range(40)]
    for _ in range(5):  # each new client closes the longest-idle connection instead of waiting behind it
        assert _get_reconnecting(live, "/readyz").status_code == 200
    time.sleep(0.2)
    still_open = sum(read_until_closed(s, 0.05)[1] is None for s in idle)
    assert still_open <= 8, still_open
    for s in idle:
        s.close()


def _get_reconnecting(live, path: str) -> httpx.Response:
    """GET with one reconnect: the client's pooled keep-alive connection is itself an idle one beyond the cap,
    which the server may close between two requests (a reset on reuse, not a lockout: a new one gets in)."""
    try:
        return live.client.get(path)
    except httpx.TransportError:
        return live.client.get(path)


def test_when_every_connection_has_a_request_in_progress_a_new_one_gets_503(make_server):
    live = make_server(max_connections=4, body_timeout_s=30, keep_alive_s=60, header_timeout_s=60)
    busy: list[socket.socket] = []
    for _ in range(4):  # heads of bodies that never come: each connection has a request in progress
        s = connect(live)
        s.sendall(raw_request("/v1/encode", b"", content_length=99))
        busy.append(s)
    time.sleep(0.3)
    data, closed = read_until_closed(connect(live), 5)
    assert data.startswith(b"HTTP/1.1 503") and b"too_many_connections" in data and b"retry-after: 1" in data
    assert closed is not None
    for s in busy:
        s.close()
    time.sleep(0.3)
    assert live.client.get("/readyz").status_code == 200


def test_info_reports_the_connection_limits(quick):
    limits = quick.client.get("/v1/info").json()["limits"]
    assert limits["max_header_bytes"] == 4096 and limits["header_timeout_s"] == 1.0
    assert limits["body_timeout_s"] == 1.0 and limits["keep_alive_s"] == 0.5
    assert limits["max_connections"] == 256
