"""What the routes share: readiness, the model's config, and handing a job to the worker."""

from __future__ import annotations

import asyncio
import time
from typing import Any

from cape_client.wire import ErrorBody
from fastapi import Request
from fastapi.security import HTTPBearer

from cape.config import CapeConfig
from service.errors import ApiError
from service.jobs import Job
from service.settings import Settings
from service.worker import NotReadyError, QueueFullError, Worker

# Each error answer the routes can give: (description, an example's code, message and field). Every error
# body is ErrorBody; service.errors and service.middleware write them.
_ERROR_DOCS: dict[int, tuple[str, str, str, str | None]] = {
    400: ("malformed body", "malformed_json", "malformed JSON body: Expecting value: line 1 column 10 (char 9)",
          "body"),
    401: ("missing or wrong API key (only when the server has keys)", "unauthorized",
          "missing or invalid API key (send Authorization: Bearer <key>)", "Authorization"),
    404: ("no such path", "not_found", "Not Found", None),
    405: ("the path exists, the method does not", "method_not_allowed", "Method Not Allowed", None),
    413: ("body or image above the limits", "body_too_large",
          "request body (Content-Length 40000000) exceeds the server limit max_body_bytes=33554432", "body"),
    415: ("a Content-Type this route does not parse", "unsupported_media_type",
          "Content-Type 'text/plain': send application/json", "Content-Type"),
    422: ("invalid field (the body names it)", "invalid_request",
          "samples: Input should be greater than or equal to 1", "samples"),
    503: ("not ready, or the queue is full (Retry-After)", "not_ready", "the model is still loading; retry shortly",
          None),
    504: ("the request's deadline passed", "timeout", "the request took longer than request_timeout_s=30.0", None),
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries for `statuses`: the ErrorBody schema and an example answer."""
    return {s: error_response_doc(s) for s in statuses}


def error_response_doc(status: int) -> dict[str, Any]:
    description, code, message, field = _ERROR_DOCS[status]
    example = {"error": {"code": code, "message": message, "field": field, "request_id": "5f0c2a7e9b1d4c3e"}}
    return {"model": ErrorBody, "description": description, "content": {"application/json": {"example": example}}}


# What every /v1 route can answer (the API key, readiness), and what routes with a body that queue a job add.
# GET /v1/info has no body and runs no job, so it answers neither 400/413/422 nor 504.
ERRORS = error_responses(401, 503)
BODY_ERRORS = error_responses(400, 413, 422, 504)
# Declares `Authorization: Bearer <key>` in OpenAPI, so /docs and generated clients send it; require_api_key
# (service.auth) does the check, and decides whether a key is needed at all.
API_KEY = HTTPBearer(auto_error=False, scheme_name="bearer",
                     description="an API key from CAPE_API_KEYS; not needed when the server has none")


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
