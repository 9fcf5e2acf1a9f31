"""What the routes share: readiness, the model's config, and handing a job to the worker."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from cape_client.wire import ErrorBody
from fastapi import Request

from cape.config import CapeConfig
from service.errors import ApiError
from service.jobs import Job
from service.settings import Settings
from service.worker import NotReadyError, QueueFullError, Worker

# The error answers every /v1 route can give, for the OpenAPI page.
ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorBody, "description": d} for s, d in (
        (400, "malformed body"), (401, "missing or wrong API key"), (413, "body or image above the limits"),
        (422, "invalid field (the body names it)"), (503, "not ready, or the queue is full (Retry-After)"),
        (504, "the request's deadline passed"))}


def settings_of(request: Request) -> Settings:
    return request.app.state.settings


def worker_of(request: Request) -> Worker:
    return request.app.state.worker


def require_ready(request: Request) -> None:
    """FastAPI dependency: /v1 answers 503 until the model is loaded and warmed up."""
    worker = worker_of(request)
    if not worker.ready.is_set():
        raise ApiError(503, "not_ready", worker.load_error or "the model is still loading; retry shortly", None,
                       {"Retry-After": "1"})


def model_config(request: Request) -> CapeConfig:
    return worker_of(request).model.config


def elapsed_ms(request: Request) -> float:
    """Milliseconds since the request entered the app (RequestContext stamps the start)."""
    return 1000 * (time.perf_counter() - request.scope.get("state", {}).get("t0", time.perf_counter()))


async def run_job(request: Request, kind: str, job: Job) -> dict[str, Any]:
    """Queue `job` on the worker and await its result, within what is left of the request's deadline."""
    settings, worker = settings_of(request), worker_of(request)
    remaining = max(settings.request_timeout_s - elapsed_ms(request) / 1000, 0.001)
    arrived = request.scope.get("state", {}).pop("arriving", False)  # set by the Arrivals middleware
    try:
        future = worker.submit(kind, job, remaining, arrived=arrived)
    except QueueFullError as exc:
        raise ApiError(503, "queue_full", f"{exc}; retry shortly", None, {"Retry-After": "1"}) from exc
    except NotReadyError as exc:
        raise ApiError(503, "not_ready", str(exc), None, {"Retry-After": "1"}) from exc
    try:
        return await asyncio.wait_for(asyncio.wrap_future(future), remaining)
    except TimeoutError as exc:
        worker.metrics.timeouts.inc()
        raise ApiError(504, "timeout", f"the request took longer than request_timeout_s="
                       f"{settings.request_timeout_s}", None) from exc
