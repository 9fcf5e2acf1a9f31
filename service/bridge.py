"""The bridge from a request to the worker: the checks made before a body is read, readiness, the model's
config, and handing a job to the worker (withdrawn when its client hangs up).

FastAPI reads and parses a declared body before any dependency runs, so the /v1 routes use `V1Route`: it
checks the API key, readiness and (routes that queue a job) admission first, then lets FastAPI read the body
through `BodyRequest` — one rule for every route: JSON that does not parse (nested too deep too) is 400
`malformed_json`, and a client that hangs up mid-body is 499 `client_disconnect`, not a 500.

Which job a route queues is read from its `response_model`: the job whose `answer` it is (`service.jobs`), so
a route declares it once, in its decorator.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import math
import time
from collections.abc import AsyncGenerator, Callable, Coroutine
from concurrent.futures import Future
from typing import Any, TypeVar

from fastapi import Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.routing import APIRoute
from pydantic import BaseModel
from starlette.requests import ClientDisconnect, HTTPConnection

from cape.config import CapeConfig
from service.auth import presented_key, require_api_key
from service.engine import Engine
from service.errors import ApiError
from service.jobs import Job, job_kind
from service.settings import Settings
from service.validation import check_json_values
from service.worker import BusyError, NotReadyError, QueueFullError, ShareExceededError, UnknownModelError, Worker

# nginx's "client closed request": the client hung up before its answer (not an error of the server's).
CLIENT_GONE = 499


def settings_of(request: HTTPConnection) -> Settings:
    return request.app.state.settings


def worker_of(request: HTTPConnection) -> Worker:
    return request.app.state.worker


def require_ready(request: Request) -> None:
    """FastAPI dependency: /v1 answers 503 until the model is loaded and warmed up."""
    worker = worker_of(request)
    if not worker.ready.is_set():
        raise ApiError(503, "not_ready", worker.load_error or "the model is still loading; retry shortly", None,
                       {"Retry-After": "1"})


def engine_of(request: HTTPConnection, name: str | None) -> Engine:
    """The engine of the model a request names (its `model` field; None: the default), or 404 unknown_model.

    The served name becomes the request's `model` metrics label (service.middleware)."""
    try:
        served, engine = worker_of(request).engine_for(name)
    except UnknownModelError as exc:
        raise ApiError(404, "unknown_model", str(exc), "model") from exc
    except NotReadyError as exc:
        raise ApiError(503, "not_ready", str(exc), None, {"Retry-After": "1"}) from exc
    request.scope.setdefault("state", {})["model"] = served
    return engine


def model_config(request: Request, name: str | None = None) -> CapeConfig:
    return engine_of(request, name).model.config


def elapsed_ms(request: Request) -> float:
    """Milliseconds since the request entered the app (RequestContext stamps the start)."""
    return 1000 * (time.perf_counter() - request.scope.get("state", {}).get("t0", time.perf_counter()))


def remaining_s(request: Request) -> float:
    """What is left of the request's deadline (`request_timeout_s` from its entry into the app)."""
    return settings_of(request).request_timeout_s - elapsed_ms(request) / 1000


def client_gone() -> ApiError:
    return ApiError(CLIENT_GONE, "client_disconnect", "the client closed the connection before its answer")


def client_of(request: HTTPConnection) -> str:
    """Whose share a request counts against: its API key (a digest, never the key), else its address."""
    if settings_of(request).api_keys and (token := presented_key(request)) is not None:
        return "key:" + hashlib.sha256(token.encode()).hexdigest()[:16]
    return "address:" + (request.client.host if request.client else "unknown")


async def busy(request: HTTPConnection, exc: BusyError) -> ApiError:
    """503 (429 for a client over its share), answered after `refusal_delay_s`, with Retry-After: the rest of
    the estimated wait (at least 1 s).

    The delay paces clients that ignore Retry-After: retried at once, refusals alone would take the CPU the
    worker needs (measured: docs/service.md, "Connections and overload"); a polite client waits as long.
    """
    delay = settings_of(request).refusal_delay_s
    await asyncio.sleep(delay)
    code = "queue_full" if isinstance(exc, QueueFullError) else "overloaded"
    retry = max(math.ceil(exc.retry_after_s - delay), 1)
    status, code = (429, "over_share") if isinstance(exc, ShareExceededError) else (503, code)
    return ApiError(status, code, f"{exc}; retry in {retry} s", None, {"Retry-After": str(retry)})


def parse_json(raw: bytes, max_values: int | None = None) -> Any:
    """The one JSON rule of every route: what does not parse is 400 malformed_json, nesting too deep too, and
    more values than `max_values` is 413 before any parsing."""
    if max_values is not None:
        check_json_values(raw, max_values, "body")
    try:
        return json.loads(raw)
    except (ValueError, RecursionError) as exc:  # RecursionError: absurdly deep nesting
        raise ApiError(400, "malformed_json", f"malformed JSON body: {exc}", "body") from exc


class BodyRequest(Request):
    """The request the /v1 handlers (and FastAPI's body parsing) read the body from. Once the whole body is in,
    an admitted request counts as arriving at the worker's queue (`Worker.arrive`), not before."""

    async def stream(self) -> AsyncGenerator[bytes, None]:
        try:
            async for chunk in super().stream():
                yield chunk
        except ClientDisconnect as exc:  # a hang-up mid-body: the client's doing, answered to nobody
            raise client_gone() from exc
        state = self.scope["state"]
        if (kind := state.pop("admitted", None)) is not None:
            worker_of(self).arrive(kind)
            state["arriving"] = kind  # run_job hands it to the worker's queue; V1Route departs it otherwise

    async def json(self) -> Any:
        """The parsed body; parsed in the thread pool, so a big body never stalls the event loop."""
        if not hasattr(self, "_json"):
            raw = await self.body()
            self._json = await run_in_threadpool(parse_json, raw, worker_of(self).max_json_values)
        return self._json


async def admit(request: Request, kind: str) -> None:
    """Admission before the body is read: 503 when the queue is full or the wait would pass the deadline."""
    try:
        worker_of(request).admit(kind, remaining_s(request))
    except BusyError as exc:
        raise await busy(request, exc) from exc
    request.scope["state"]["admitted"] = kind  # BodyRequest counts it arriving once its body is in


def check_model_query(request: Request, read: bool) -> None:
    """`?model=` where the route does not read it (the body names the model) or given twice: 400, never a
    silent answer by another model."""
    given = request.query_params.getlist("model")
    if len(given) > 1:
        raise ApiError(400, "bad_request", f"?model= given {len(given)} times: name one model", "model")
    if given and not read:
        raise ApiError(400, "bad_request", f"?model={given[0]} is not read by {request.method} "
                       f"{request.url.path}: send it as the body's `model` field", "model")


class V1Route(APIRoute):
    """A /v1 route: the key, readiness and admission are checked before FastAPI reads the body."""

    @property
    def kind(self) -> str | None:
        """The kind of job the route queues (admission counts it before the body): its answer's job's."""
        return job_kind(self.response_model)

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler, kind = super().get_route_handler(), self.kind
        # A route that reads ?model= declares it in its OpenAPI parameters (GET /v1/info): one place for both.
        reads_model_query = any(p.get("name") == "model" and p.get("in") == "query"
                                for p in (self.openapi_extra or {}).get("parameters", []))

        async def checked(request: Request) -> Response:
            request = BodyRequest(request.scope, request.receive)
            require_api_key(request)
            check_model_query(request, reads_model_query)
            require_ready(request)
            if kind is None:
                return await handler(request)
            await admit(request, kind)
            try:
                return await handler(request)
            finally:
                request.scope["state"].pop("admitted", None)
                if request.scope["state"].pop("arriving", None):  # answered (an error) before queueing
                    worker_of(request).depart(kind)

        return checked


A = TypeVar("A", bound=BaseModel)


async def answer(request: Request, job_type: type[Job[Any, A]], body: BaseModel) -> A:
    """Validate `body` into a job for the model it names (image decoding: off the event loop), run it, and
    return its answer."""
    engine = engine_of(request, getattr(body, "model", None))
    job = await run_in_threadpool(job_type.build, body, engine.model.config, settings_of(request))
    return await run_job(request, job, engine.name)


async def run_job(request: Request, job: Job[Any, A], model: str | None = None) -> A:
    """Queue `job` for `model` (None: the default) on the worker and await its answer, within what is left of
    the request's deadline.

    A client that hung up (while its images were decoded, or while its job waited) gets no job run for it:
    it is not queued, or it is withdrawn from the queue.
    """
    worker = worker_of(request)
    if await request.is_disconnected():
        worker.metrics.abandoned.inc()
        raise client_gone()
    remaining = max(remaining_s(request), 0.001)
    arrived = bool(request.scope["state"].pop("arriving", None))  # set by admission (V1Route)
    future = await queue_job(request, job, model, remaining, arrived)
    return await _outcome(request, worker, future, remaining)


async def queue_job(conn: HTTPConnection, job: Job[Any, Any], model: str | None, remaining: float,
                    arrived: bool = False) -> Future:
    """Hand `job` to the worker's queue (its admission: the queue, the cost and the client's share), or the
    4xx/5xx that refuses it."""
    try:
        return worker_of(conn).submit(job, remaining, arrived=arrived, model=model, client=client_of(conn))
    except BusyError as exc:
        raise await busy(conn, exc) from exc
    except NotReadyError as exc:
        raise ApiError(503, "not_ready", str(exc), None, {"Retry-After": "1"}) from exc


async def _outcome(request: Request, worker: Worker, future: Future, remaining: float) -> Any:
    """The job's result; or, first, the client's hang-up (499) or the deadline (504), which withdraw it."""
    result, hang_up = asyncio.wrap_future(future), asyncio.ensure_future(_hang_up(request))
    withdrawn = False
    try:
        done, _ = await asyncio.wait({result, hang_up}, timeout=remaining, return_when=asyncio.FIRST_COMPLETED)
    finally:
        hang_up.cancel()
        if not result.done():
            withdrawn = worker.withdraw(future)
            result.cancel()  # a job already running finishes; its answer goes nowhere
    if result in done:
        return result.result()
    if hang_up in done:
        if withdrawn:
            worker.metrics.abandoned.inc()
        raise client_gone()
    raise deadline_passed(request)


async def job_result(conn: HTTPConnection, future: Future, remaining: float) -> Any:
    """The job's result, or 504 once `remaining` seconds pass (the job withdrawn): for connections whose
    hang-up the caller learns otherwise (a websocket's next receive)."""
    result = asyncio.wrap_future(future)
    try:
        return await asyncio.wait_for(asyncio.shield(result), timeout=remaining)
    except TimeoutError:
        worker_of(conn).withdraw(future)
        result.cancel()
        raise deadline_passed(conn) from None


def deadline_passed(conn: HTTPConnection) -> ApiError:
    worker_of(conn).metrics.timeouts.inc()
    return ApiError(504, "timeout", f"the request took longer than request_timeout_s="
                    f"{settings_of(conn).request_timeout_s}", None)


async def _hang_up(request: Request) -> None:
    """Returns when the client disconnects: with the body read, the next ASGI message is the disconnect."""
    while (await request.receive())["type"] != "http.disconnect":
        pass
