"""WS /v1/openpi: openpi's websocket policy protocol, so openpi-client (and LeRobot, IsaacLab-Arena, ...) plan
with CAPE unchanged: `WebsocketClientPolicy(host="ws://HOST:PORT/v1/openpi", api_key=K).infer(obs)`.

The handshake checks the key (`Authorization: Api-Key K`, as openpi-client sends it, or `Bearer K`), the
connection's model (`?model=`), readiness and `max_websockets`; a refusal is the HTTP error answer of
/v1. Then the server sends the model card, and answers each observation (service.openpi) with a plan: the
same job, queue, batching and limits as POST /v1/plan, so websocket and HTTP robots are batched together.
A bad message gets a text frame (the error body of /v1) and the connection stays open; a message above
`max_body_bytes` is closed with 1009 by the websocket layer; a connection silent for `websocket_idle_s`
is closed with 1001.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import APIRouter, WebSocket
from fastapi.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from cape.errors import CapeInputError
from service.auth import require_api_key
from service.bridge import engine_of, job_result, queue_job, require_ready, settings_of, worker_of
from service.engine import Engine
from service.errors import ApiError, error_body, error_response, input_api_error
from service.jobs import PlanJob
from service.metrics import record_request
from service.middleware import log_access
from service.openpi import answer_message, observation, pack, unpack
from service.routers.info import model_card

log = logging.getLogger("cape.service")
router = APIRouter(tags=["openpi"])  # not under the /v1 prefix's HTTP Bearer dependency: checked here
ENDPOINT = "/v1/openpi"


@router.websocket(ENDPOINT)
async def openpi(ws: WebSocket) -> None:
    model = ws.query_params.get("model")
    try:
        engine = _handshake(ws, model)
    except ApiError as exc:
        _record(ws, exc.status_code, 0.0)
        await ws.send_denial_response(error_response(None, exc.status_code, exc.code, exc.message, exc.field,
                                                     exc.headers))
        return
    async with _connection(ws):
        await ws.accept()
        await ws.send_bytes(pack(model_card(ws, engine).model_dump()))
        while (message := await _receive(ws)) is not None:
            await _answer(ws, message, model)


def _handshake(ws: WebSocket, model: str | None) -> Engine:
    """The engine of the connection's model (`?model=`, None: the default; 404 now, not on the first message),
    once the key, readiness and room are checked."""
    require_api_key(ws)
    require_ready(ws)
    engine = engine_of(ws, model)
    limit = settings_of(ws).max_websockets
    if getattr(ws.app.state, "websockets", 0) >= limit:
        raise ApiError(503, "too_many_connections", f"the server holds max_websockets={limit} websockets; retry "
                       "shortly", None, {"Retry-After": "1"})
    return engine


@asynccontextmanager
async def _connection(ws: WebSocket) -> AsyncIterator[None]:
    """Counted while open (`max_websockets`, the cape_websockets gauge; one event loop, so no lock)."""
    state, gauge = ws.app.state, worker_of(ws).metrics.websockets
    state.websockets = getattr(state, "websockets", 0) + 1
    gauge.set(state.websockets)
    try:
        yield
    except WebSocketDisconnect:
        pass  # the client left mid-answer
    finally:
        state.websockets -= 1
        gauge.set(state.websockets)


async def _receive(ws: WebSocket) -> dict[str, Any] | None:
    """The next message, or None once the client closes or stays silent for `websocket_idle_s`."""
    idle = settings_of(ws).websocket_idle_s
    try:
        message = await asyncio.wait_for(ws.receive(), timeout=idle)
    except TimeoutError:
        await ws.close(1001, f"idle for websocket_idle_s={idle:g} s")
        return None
    return None if message["type"] == "websocket.disconnect" else message


async def _answer(ws: WebSocket, message: dict[str, Any], model: str | None) -> None:
    """One observation -> one plan (a binary frame) or one error (a text frame); metered like a request."""
    t0, status = time.perf_counter(), 500
    try:
        reply = await _plan(ws, message, model, t0)
        status = 200
    except (ApiError, CapeInputError) as exc:  # CapeInputError: from the build, or the worker's plan
        error = exc if isinstance(exc, ApiError) else input_api_error(exc)
        status, reply = error.status_code, _error_text(error.code, error.message, error.field)
    except Exception:  # answered as a plain 500; the connection and the server keep serving
        log.exception("unhandled error in an openpi message", extra={"path": ENDPOINT})
        reply = _error_text("internal", "internal server error (logged)", None)
    finally:
        _record(ws, status, time.perf_counter() - t0)
    await (ws.send_bytes(reply) if isinstance(reply, bytes) else ws.send_text(reply))


async def _plan(ws: WebSocket, message: dict[str, Any], model: str | None, t0: float) -> bytes:
    if message.get("bytes") is None:
        raise ApiError(400, "malformed_message", "a text frame; send the observation as a binary msgpack frame "
                       "(openpi_client.msgpack_numpy)", "message")
    engine_name, job = await run_in_threadpool(_job, ws, message["bytes"], model)  # unpack and decode off the loop
    decode_ms = 1000 * (time.perf_counter() - t0)
    remaining = max(settings_of(ws).request_timeout_s - decode_ms / 1000, 0.001)
    result = await job_result(ws, await queue_job(ws, job, engine_name, remaining), remaining)
    result.timing_ms.update(decode=decode_ms, total=1000 * (time.perf_counter() - t0))
    return pack(answer_message(result))


def _job(ws: WebSocket, raw: bytes, model: str | None) -> tuple[str, PlanJob]:
    req = observation(unpack(raw), model)
    engine = engine_of(ws, req.model)
    return engine.name, PlanJob.build(req, engine.model.config, settings_of(ws))


def _error_text(code: str, message: str, field: str | None) -> str:
    """The error body of /v1 as a text frame: openpi-client raises it as RuntimeError."""
    return json.dumps(error_body(code, message, field).model_dump())


def _record(ws: WebSocket, status: int, seconds: float) -> None:
    """A handshake refusal or a message, in the request metrics and the access log (method "WS"), labelled with
    the model that answered (recorded by `engine_of`, as for HTTP requests)."""
    model = ws.scope.get("state", {}).get("model", "")
    record_request(worker_of(ws).metrics, ENDPOINT, "WS", status, model, seconds)
    if settings_of(ws).access_log:
        log_access(ws.scope, "WS", ENDPOINT, status, model, seconds)
