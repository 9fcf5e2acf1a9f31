"""Connection limits below the app: header size, header/body read timeouts, idle timeout, open connections.

uvicorn bounds none of these by itself: its `timeout_keep_alive` runs only *between* requests (a socket that
connects and sends nothing stays open forever), nothing times out a head or a body trickled a byte at a time,
and with httptools (its default when installed) headers have no size limit at all. ASGI middleware cannot help
either — it runs only once a whole head has arrived. So the server speaks HTTP through `LimitedH11Protocol`,
uvicorn's h11 protocol with:

- the head (request line + headers) bounded by h11's incomplete-event limit (`max_header_bytes`; above it
  the answer is 431 and the connection is closed);
- the head due within `header_timeout_s` of the connection opening (or of the previous answer), the body
  within `body_timeout_s` of the head; late ones are closed (a late body reaches the app as a disconnect);
- a connection that sends nothing closed after `keep_alive_s`, before its first request too;
- a head with both `Content-Length` and `Transfer-Encoding` refused with 400 and the connection closed (RFC
  9112 §6.3: a proxy that frames by Content-Length would pass a request smuggled in the chunked body; h11
  itself already refuses differing Content-Lengths and any Transfer-Encoding but `chunked`);
- at most `max_connections` open: a new one beyond it closes the oldest idle connection (one with no request
  in progress: idle keep-alive, or still sending its head), so a flood of idle sockets cannot lock out
  /readyz; when every connection has a request in progress, the new one gets 503 and is closed.

`uvicorn_config` is the one place the server's uvicorn config is built (`cape serve` and the tests' LiveServer).
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from dataclasses import dataclass, fields
from http import HTTPStatus
from typing import Any, ClassVar, Literal

import h11
import uvicorn
from cape_client.wire import ErrorBody, ErrorDetail
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import Settings

log = logging.getLogger("cape.service")
Phase = Literal["head", "body", "app", "closed"]
# File handles the process needs besides its sockets: checkpoint, logs, torch's and the thread pool's.
_RESERVED_FILES = 64


@dataclass(frozen=True)
class ConnectionLimits:
    header_bytes: int
    header_timeout_s: float
    body_timeout_s: float
    keep_alive_s: float
    max_connections: int

    def __post_init__(self) -> None:
        for name in (f.name for f in fields(self)):
            if getattr(self, name) <= 0:
                raise ValueError(f"ConnectionLimits.{name}={getattr(self, name)} must be positive "
                                 "(fix: the CAPE_* setting of the same meaning, see docs/service.md)")

    @classmethod
    def from_settings(cls, s: Settings) -> ConnectionLimits:
        return cls(s.max_header_bytes, s.header_timeout_s, s.body_timeout_s, s.keep_alive_s,
                   _within_file_limit(s.max_connections))


def _within_file_limit(wanted: int) -> int:
    """Each connection is a file handle: more connections than the process may open would fail accept()."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or wanted <= soft - _RESERVED_FILES:
        return wanted
    capped = max(soft - _RESERVED_FILES, 2)
    log.warning(f"max_connections={wanted} lowered to {capped}: the process may open {soft} files "
                "(fix: raise `ulimit -n`, or set CAPE_MAX_CONNECTIONS below it)")
    return capped


class StrictConnection(h11.Connection):
    """h11's server connection, refusing the framing h11 lets through: Content-Length with Transfer-Encoding."""

    refusal: str | None = None  # why the last head was refused, for the 400's message

    def next_event(self) -> Any:
        event = super().next_event()
        if isinstance(event, h11.Request):
            names = {name for name, _ in event.headers}
            if b"content-length" in names and b"transfer-encoding" in names:
                self.refusal = ("Content-Length together with Transfer-Encoding (RFC 9112 section 6.3); "
                                "fix: send one of them")
                raise h11.RemoteProtocolError(self.refusal, 400)
        return event


class LimitedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol, plus the limits above. `protocol_class` binds `limits` per server."""

    limits: ClassVar[ConnectionLimits]

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.conn = StrictConnection(h11.SERVER, self.limits.header_bytes)
        self._timer: asyncio.TimerHandle | None = None
        self._watching: tuple[Phase, int] = ("closed", 0)
        self._since = time.monotonic()  # when the current phase began: the longest idle is closed first
        self._head = b""  # the start of the head now arriving, up to the limit
        self._upgraded = False  # a websocket now: the transport has another protocol, our deadlines are off

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if not self._make_room():
            self._reply_and_close(503, "too_many_connections", "the server holds max_connections="
                                  f"{self.limits.max_connections} connections, each with a request in progress; "
                                  "retry shortly", {"retry-after": "1"})
            return
        # uvicorn arms its idle timer only after an answer: a socket that never sends would stay open forever.
        self.timeout_keep_alive_task = self.loop.call_later(self.limits.keep_alive_s, self.timeout_keep_alive_handler)
        self._watch()

    def data_received(self, data: bytes) -> None:
        if self._head_too_long(data):
            self._too_long()
            return
        super().data_received(data)
        self._watch()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._watch()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timer()
        super().connection_lost(exc)

    def handle_websocket_upgrade(self, event: h11.Request) -> None:
        """The connection becomes a websocket (WS /v1/openpi), with its own limits: the HTTP deadlines stop."""
        self._upgraded = True
        self._cancel_timer()
        if self.timeout_keep_alive_task is not None:
            self.timeout_keep_alive_task.cancel()
            self.timeout_keep_alive_task = None
        super().handle_websocket_upgrade(event)

    def send_400_response(self, msg: str) -> None:
        """uvicorn's answer to an unparseable request: 431 when it is the head's size, and our error body."""
        if len(self.conn.trailing_data[0]) > self.limits.header_bytes:
            self._too_long()
        else:
            self._reply_and_close(400, "bad_request", f"invalid HTTP request ({self.conn.refusal or msg})")

    # --- the limits ---------------------------------------------------------------------------------------

    def _head_too_long(self, data: bytes) -> bool:
        """Whether the head now arriving passed the limit. h11's own limit bounds only a head that is still
        incomplete after a read, so a head that arrives whole in one read (up to 256 KiB) would pass it."""
        if self.conn.their_state is not h11.IDLE:  # a body (or a refused body) arriving, not a head
            self._head = b""
            return False
        self._head = (self._head + data)[: self.limits.header_bytes + 4]
        if b"\r\n\r\n" in self._head:
            self._head = b""
            return False
        return len(self._head) > self.limits.header_bytes

    def _too_long(self) -> None:
        self._reply_and_close(431, "header_too_large", "the request line and headers exceed the server limit "
                              f"max_header_bytes={self.limits.header_bytes}")

    def phase(self) -> Phase:
        """What the connection waits for: a head (idle or arriving), a body, or the app's answer."""
        if self.transport is None or self.transport.is_closing():
            return "closed"
        cycle = self.cycle
        if cycle is None or cycle.response_complete:
            return "head"
        return "body" if cycle.more_body and not cycle.disconnected else "app"

    def _watch(self) -> None:
        """(Re)arm the deadline when the phase changes; a phase keeps the deadline it started with."""
        phase = self.phase()
        key = (phase, id(self.cycle))
        if key == self._watching or self._upgraded:
            return
        self._cancel_timer()
        self._watching, self._since = key, time.monotonic()
        timeout = {"head": self.limits.header_timeout_s, "body": self.limits.body_timeout_s}.get(phase)
        if timeout is not None:
            self._timer = self.loop.call_later(timeout, self._expire, phase, timeout)

    def _expire(self, phase: Phase, timeout: float) -> None:
        self._timer = None
        if self.phase() == phase and not self.transport.is_closing():
            log.info(f"closed a connection: its request {phase} took longer than {timeout} s",
                     extra={"client": (self.client or ("", 0))[0], "phase": phase})
            self.transport.close()  # mid-body, the app sees http.disconnect (counted as status 499)

    def _cancel_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _make_room(self) -> bool:
        """Within the cap, or room made by closing the longest-idle connection; False if none is idle."""
        if len(self.connections) <= self.limits.max_connections:  # the common case: no scan per connection
            return True
        open_ = [c for c in self.connections if isinstance(c, LimitedH11Protocol) and c.phase() != "closed"]
        if len(open_) <= self.limits.max_connections:
            return True
        idle = [c for c in open_ if c is not self and c.phase() == "head"]
        if not idle:
            return False
        min(idle, key=lambda c: c._since).transport.close()
        return True

    def _reply_and_close(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        """A complete answer written below h11 (which cannot answer before a request), then close."""
        body = ErrorBody(error=ErrorDetail(code=code, message=message, field=None, request_id=None))
        data = body.model_dump_json().encode()
        lines = [f"HTTP/1.1 {status} {HTTPStatus(status).phrase}", "content-type: application/json",
                 f"content-length: {len(data)}", "connection: close",
                 *(f"{k}: {v}" for k, v in (headers or {}).items())]
        self.transport.write(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + data)
        self.transport.close()


def protocol_class(limits: ConnectionLimits) -> type[LimitedH11Protocol]:
    """A protocol class bound to `limits` (uvicorn builds protocols from a class, so limits ride on it)."""
    return type("LimitedH11Protocol", (LimitedH11Protocol,), {"limits": limits})


def uvicorn_config(app: Any, settings: Settings, **overrides: Any) -> uvicorn.Config:
    """The server's uvicorn config: our access log replaces uvicorn's, and the connection limits apply."""
    limits = ConnectionLimits.from_settings(settings)
    options: dict[str, Any] = {
        "host": settings.host, "port": settings.port, "http": protocol_class(limits),
        # WS /v1/openpi: a message is bounded like a body; no compression (openpi-client sends none, and
        # inflating is work and memory a client could ask for)
        "ws": "websockets-sansio", "ws_max_size": settings.max_body_bytes, "ws_per_message_deflate": False,
        "h11_max_incomplete_event_size": limits.header_bytes, "timeout_keep_alive": limits.keep_alive_s,
        "log_config": None, "access_log": False, "timeout_graceful_shutdown": 10}
    return uvicorn.Config(app, **{**options, **overrides})
