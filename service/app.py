"""The app factory: `create_app(Settings())` -> FastAPI. `serve(settings)` runs it under uvicorn.

The lifespan starts the worker thread, which loads each served checkpoint once (`Settings.model_paths`) and
warms it up (a tiny plan) before /readyz turns 200; until then /v1 answers 503 with Retry-After. The server
accepts connections meanwhile, so orchestrators can tell "alive but loading" (/healthz 200, /readyz 503) from
"dead".
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from cape_client.wire import ErrorBody, PlanRequest
from fastapi import FastAPI, Security
from fastapi.routing import APIRoute

import cape
from cape.checkpoint import load_checkpoint
from cape.model import CapeModel
from service import errors, logs
from service.auth import API_KEY
from service.errors import error_response_doc
from service.examples import RESPONSE_EXAMPLES
from service.metrics import Metrics
from service.middleware import BodyLimit, RequestContext
from service.routers import routers
from service.routers.plan import form_schema
from service.settings import Settings
from service.worker import Loader, Worker

DESCRIPTION = """CAPE world-model planning: send a camera image and a goal image, get actions back.

Images are base64 PNG/JPEG strings in JSON (`POST /v1/plan`), or image files in multipart/form-data
(`POST /v1/plan/form`, for curl -F); actions are nested lists in the checkpoint's raw units (see /v1/info).
Errors are `{"error": {"code", "message", "field", "request_id"}}`, for every status: also 404 (no such
path) and 405 (a path answered with another method), which any request can get (components.responses).
With API keys configured, /v1 needs `Authorization: Bearer <key>`.
"""


def load_settings_checkpoint(settings: Settings) -> CapeModel:
    """The default loader: the checkpoint named by the settings, on their device."""
    return load_checkpoint(settings.checkpoint, device=settings.device)


def create_app(settings: Settings | None = None, *, loader: Loader | None = None) -> FastAPI:
    """`loader` replaces checkpoint loading, called once per model with `settings.for_model(name)` (tests use
    it to hold the server in its loading state)."""
    settings = settings or Settings()
    metrics = Metrics()
    worker = Worker(settings, loader or load_settings_checkpoint, metrics)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        worker.start()
        try:
            yield
        finally:
            worker.stop()

    app = FastAPI(title="CAPE planning service", version=cape.__version__, description=DESCRIPTION,
                  lifespan=lifespan, generate_unique_id_function=_operation_id)
    app.state.settings, app.state.worker = settings, worker
    for router in routers():  # /v1 declares the Bearer key in OpenAPI; health and metrics are open
        app.include_router(router, dependencies=[Security(API_KEY)] if router.prefix == "/v1" else [])
    errors.install(app)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(RequestContext, metrics=metrics, enabled=settings.access_log)  # outermost
    _extend_openapi(app, key_required=bool(settings.api_keys))
    return app


def _operation_id(route: APIRoute) -> str:
    """The handler's name (plan, plan_form, encode, info, ...): what a generated client's functions are called."""
    return route.name


def _extend_openapi(app: FastAPI, key_required: bool) -> None:
    """Add what FastAPI cannot infer: the hand-parsed plan bodies, the framework's 404/405, the answers'
    examples, and (on an open server) that the Bearer key is optional."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = base()
        components = schema.setdefault("components", {})
        _add_plan_bodies(components.setdefault("schemas", {}))
        components["responses"] = {"NotFound": _error_component(404), "MethodNotAllowed": _error_component(405)}
        _add_examples(schema)
        if not key_required:
            for op in _operations(schema):
                if "security" in op:
                    op["security"].append({})  # {}: no key is also accepted (OpenAPI's "optional")
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _add_plan_bodies(schemas: dict[str, Any]) -> None:
    """/v1/plan and /v1/plan/form parse their bodies by hand, so their schemas are added here."""
    defs = PlanRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(defs.pop("$defs", {}))
    schemas["PlanRequest"] = defs
    schemas["PlanForm"] = form_schema(PlanRequest)


def _error_component(status: int) -> dict[str, Any]:
    doc = error_response_doc(status)
    doc.pop("model")
    doc["content"]["application/json"]["schema"] = {"$ref": f"#/components/schemas/{ErrorBody.__name__}"}
    return doc


def _add_examples(schema: dict[str, Any]) -> None:
    """Each response model's example, on its schema and on every 200 answer that returns it."""
    schemas = schema["components"]["schemas"]
    examples = {f"#/components/schemas/{cls.__name__}": ex for cls, ex in RESPONSE_EXAMPLES.items()}
    for cls, example in RESPONSE_EXAMPLES.items():
        if cls.__name__ in schemas:
            schemas[cls.__name__]["examples"] = [example]
    for op in _operations(schema):
        media = op["responses"].get("200", {}).get("content", {}).get("application/json", {})
        if (ref := media.get("schema", {}).get("$ref")) in examples:
            media.setdefault("example", examples[ref])


def _operations(schema: dict[str, Any]) -> list[dict[str, Any]]:
    return [op for path in schema["paths"].values() for op in path.values()]


def serve(settings: Settings) -> None:
    """Run the app under uvicorn with JSON logs and the connection limits (service.connections)."""
    import uvicorn

    from service.connections import uvicorn_config  # lazy: uvicorn is the `serve` extra

    logs.configure(settings.log_level)
    uvicorn.Server(uvicorn_config(create_app(settings), settings)).run()
