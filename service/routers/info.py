"""GET /v1/info: the model card a client needs (image size, action dim and names, horizon, checkpoint), of the
default model or of `?model=NAME`; GET /v1/models: every served model with its card."""

from __future__ import annotations

from typing import TypeVar

from cape_client.wire import (
    MODEL_NAME_PATTERN,
    ActionContract,
    Batching,
    InfoResponse,
    ModelEntry,
    ModelsResponse,
    PlanDefaults,
    ServerLimits,
)
from fastapi import APIRouter, Request
from pydantic import BaseModel
from starlette.requests import HTTPConnection

import cape
from cape import threads
from cape.envs import env_of_model
from cape.model import CapeModel
from cape.plan.cem import DEFAULTS
from cape.plan.costs import model_spaces, space_horizon
from cape.plan.inverse import model_default_planner, model_planners
from service.bridge import V1Route, engine_of, settings_of, worker_of
from service.engine import Engine
from service.errors import ERRORS, MODEL_ERRORS
from service.settings import Settings

M = TypeVar("M", bound=BaseModel)
router = APIRouter(prefix="/v1", tags=["info"], route_class=V1Route, responses=ERRORS)  # checks key, readiness


# `?model=` is read by hand and documented here: a declared parameter would add FastAPI's 422 to the route, and
# any name that is not served (a malformed one too) is simply 404 unknown_model.
_MODEL_QUERY = {"parameters": [{"name": "model", "in": "query", "required": False, "schema": {
    "type": "string", "pattern": MODEL_NAME_PATTERN}, "description": "which served model (GET /v1/models); "
    "default: the first"}]}


@router.get("/info", response_model=InfoResponse, summary="Model card and server limits",
            openapi_extra=_MODEL_QUERY, responses=MODEL_ERRORS)
async def info(request: Request) -> InfoResponse:
    return model_card(request, engine_of(request, request.query_params.get("model")))


@router.get("/models", response_model=ModelsResponse, summary="The served models, each with its model card")
async def models(request: Request) -> ModelsResponse:
    names = worker_of(request).names
    return ModelsResponse(default=names[0], models=[
        ModelEntry(name=n, default=i == 0, info=model_card(request, engine_of(request, n)))
        for i, n in enumerate(names)])


def model_card(request: HTTPConnection, engine: Engine) -> InfoResponse:
    s = settings_of(request)
    cfg = engine.model.config
    checkpoint = getattr(engine.model, "checkpoint_info", None)
    return InfoResponse(
        encoder=cfg.encoder, image_size=cfg.image_size, action_dim=cfg.action_dim,
        action_names=list(cfg.action_names), horizon=cfg.horizon,
        space_horizons={space: space_horizon(cfg, space) for space in model_spaces(engine.model)},
        checkpoint_sha256=checkpoint.sha256 if checkpoint else "", model=cfg.name, embedding_dim=cfg.proj_dim,
        parameters=engine.parameters, device=s.device, dtype=s.dtype_choice.dtype,
        dtype_reason=s.dtype_choice.reason, threads=threads.describe(s.threads), version=cape.__version__,
        defaults=PlanDefaults(horizon=min(s.default_horizon, cfg.horizon), samples=s.default_samples,
                              iterations=s.default_iterations, elites=s.default_elites),
        default_space=s.space_for(cfg), default_cost=DEFAULTS.cost, default_planner=model_default_planner(cfg),
        planners=list(model_planners(cfg)),
        limits=from_settings(ServerLimits, s), batching=from_settings(Batching, s),
        action_mean=engine.model.action_mean.tolist(), action_std=engine.model.action_std.tolist(),
        action_contract=_contract(engine.model), name=engine.name,
        recent_plan_ms=worker_of(request).recent_plan_ms[engine.name].summary())


def _contract(model: CapeModel) -> ActionContract | None:
    c = model.action_contract
    if c is None:
        return None
    return ActionContract(names=list(model.config.action_names), **{**c.to_dict(), "env": env_of_model(model)})


def from_settings(model: type[M], settings: Settings) -> M:
    """The settings of the same names as the model's fields (CAPE_MAX_SAMPLES -> limits.max_samples)."""
    return model(**{k: getattr(settings, k) for k in model.model_fields})
