"""Pure-ASGI middleware (no BaseHTTPMiddleware: it buffers bodies and breaks streaming checks).

- `RequestContext` (outermost): a request id (the client's X-Request-ID when sane, else a new one) echoed in
  the response header; one JSON access-log line and a latency observation per request; and the last line of
  defence — an unexpected exception is logged with its traceback and answered as a plain 500.
- `BodyLimit`: bodies above `max_body_bytes` are refused 413, by Content-Length up front and by counting the
  streamed bytes (chunked uploads carry no Content-Length).
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from typing import Any

from cape_client.wire import ErrorBody
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import ApiError, error_body
from service.metrics import Metrics, record_request

access_log = logging.getLogger("cape.access")
log = logging.getLogger("cape.service")
_SANE_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


class RequestContext:
    def __init__(self, app: ASGIApp, metrics: Metrics, enabled: bool = True) -> None:
        self.app, self.metrics, self.enabled = app, metrics, enabled

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = _request_id(scope)
        t0 = time.perf_counter()
        scope.setdefault("state", {}).update(request_id=rid, t0=t0)
        state: dict[str, Any] = {"status": 500, "started": False}

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                state["status"], state["started"] = message["status"], True
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            log.exception("unhandled error", extra={"request_id": rid, "path": scope.get("path")})
            if not state["started"]:
                await _send_json(send_with_id, 500, _internal(rid))
        finally:
            self._record(scope, rid, int(state["status"]), time.perf_counter() - t0)

    def _record(self, scope: Scope, rid: str, status: int, seconds: float) -> None:
        route = scope.get("route")
        # Only matched routes become labels: arbitrary 404 paths must not grow the metric's cardinality.
        endpoint = getattr(route, "path", None) or "unmatched"
        method = scope.get("method", "")
        model = scope.get("state", {}).get("model", "")  # set once a /v1 route knows which model answers
        record_request(self.metrics, endpoint, method, status, model, seconds)
        if self.enabled:
            log_access(scope, method, endpoint, status, model, seconds, rid)


def log_access(scope: Scope, method: str, endpoint: str, status: int, model: str, seconds: float,
               request_id: str | None = None) -> None:
    """One JSON access-log line: an HTTP request, or an openpi message (method "WS")."""
    client = scope.get("client") or ("", 0)
    access_log.info(json.dumps({"event": "access", **({"request_id": request_id} if request_id else {}),
                                "method": method, "path": scope.get("path"), "endpoint": endpoint, "status": status,
                                "duration_ms": round(1000 * seconds, 2), "client": client[0],
                                **({"model": model} if model else {})}))


class BodyLimit:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            rid = scope.get("state", {}).get("request_id")
            await _send_json(send, 413, _too_large(self.max_bytes, f"Content-Length {declared}", rid))
            return
        received = 0

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise ApiError(413, "body_too_large", f"request body exceeds the server limit "
                               f"max_body_bytes={self.max_bytes}", "body")
            return message

        await self.app(scope, counted, send)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # h11 rejects malformed lengths before we see them; stay permissive here
    return None


def _request_id(scope: Scope) -> str:
    for name, value in scope.get("headers", []):
        if name == b"x-request-id":
            text = value.decode("latin-1")
            if _SANE_ID.match(text):
                return text
    return uuid.uuid4().hex


def _internal(rid: str) -> ErrorBody:
    return error_body("internal", f"internal server error (logged with request id {rid})", None, rid)


def _too_large(limit: int, got: str, rid: str | None) -> ErrorBody:
    return error_body("body_too_large", f"request body ({got}) exceeds the server limit max_body_bytes={limit}",
                      "body", rid)


async def _send_json(send: Send, status: int, body: ErrorBody) -> None:
    data = json.dumps(body.model_dump()).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]})
    await send({"type": "http.response.body", "body": data})
