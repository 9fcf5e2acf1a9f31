"""GET /healthz (alive), /readyz (503 until loaded and warmed), /metrics (Prometheus). No API key needed."""

from __future__ import annotations

from cape_client.wire import HealthResponse, ReadyResponse
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.bridge import worker_of
from service.examples import METRICS, READY_LOADING

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthResponse, summary="Liveness: the process answers")
async def healthz() -> HealthResponse:
    return HealthResponse(status="ok")


@router.get("/readyz", response_model=ReadyResponse,
            responses={503: {"model": ReadyResponse, "description": "loading or failed (Retry-After)",
                             "content": {"application/json": {"example": READY_LOADING}}}},
            summary="Readiness: 200 once the model is loaded and warmed up, 503 before")
async def readyz(request: Request) -> Response:
    worker = worker_of(request)
    if worker.ready.is_set():
        return JSONResponse(ReadyResponse(status="ready").model_dump())
    status = "failed" if worker.load_error else "loading"
    body = ReadyResponse(status=status, detail=worker.load_error)
    return JSONResponse(body.model_dump(), status_code=503, headers={"Retry-After": "1"})


@router.get("/metrics", summary="Prometheus metrics", response_class=Response, responses={200: {
    "description": "Prometheus text exposition format",
    "content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}, "example": METRICS}}}})
async def metrics(request: Request) -> Response:
    return Response(generate_latest(worker_of(request).metrics.registry), media_type=CONTENT_TYPE_LATEST)
