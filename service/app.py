"""The app factory: `create_app(Settings())` -> FastAPI. `serve(settings)` runs it under uvicorn.

The lifespan starts the worker thread, which loads the checkpoint once and warms up (a tiny plan) before
/readyz turns 200; until then /v1 answers 503 with Retry-After. The server accepts connections meanwhile, so
orchestrators can tell "alive but loading" (/healthz 200, /readyz 503) from "dead".
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from cape_client.wire import PlanRequest
from fastapi import FastAPI

import cape
from cape.checkpoint import load_checkpoint
from cape.model import CapeModel
from service import errors, logs
from service.metrics import Metrics
from service.middleware import Arrivals, BodyLimit, RequestContext
from service.routers import health, info, model, plan
from service.settings import Settings
from service.worker import Loader, Worker

DESCRIPTION = """CAPE world-model planning: send a camera image and a goal image, get actions back.

Images are base64 PNG/JPEG strings (or multipart files on /v1/plan); actions are nested lists in the
checkpoint's raw units (see /v1/info). Errors are `{"error": {"code", "message", "field"}}`.
"""


def load_model(settings: Settings) -> CapeModel:
    """The default loader: the checkpoint named by the settings, on their device."""
    return load_checkpoint(settings.checkpoint, device=settings.device)


def create_app(settings: Settings | None = None, *, loader: Loader | None = None) -> FastAPI:
    """`loader` replaces checkpoint loading (tests use it to hold the server in its loading state)."""
    settings = settings or Settings()
    metrics = Metrics()
    worker = Worker(settings, loader or load_model, metrics)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        worker.start()
        try:
            yield
        finally:
            worker.stop()

    app = FastAPI(title="CAPE planning service", version=cape.__version__, description=DESCRIPTION,
                  lifespan=lifespan)
    app.state.settings, app.state.worker = settings, worker
    for r in (plan.router, model.router, info.router, health.router):
        app.include_router(r)
    errors.install(app)
    app.add_middleware(Arrivals, worker=worker)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(RequestContext, metrics=metrics, enabled=settings.access_log)  # outermost
    _document_plan_body(app)
    return app


def _document_plan_body(app: FastAPI) -> None:
    """/v1/plan parses its body by hand (JSON or multipart), so add PlanRequest to the schema ourselves."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = base()
        defs = PlanRequest.model_json_schema(ref_template="#/components/schemas/{model}")
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.update(defs.pop("$defs", {}))
        components["PlanRequest"] = defs
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def serve(settings: Settings) -> None:
    """Run the app under uvicorn with JSON logs (our access log replaces uvicorn's)."""
    import uvicorn

    logs.configure(settings.log_level)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_config=None,
                access_log=False, timeout_graceful_shutdown=10)
