"""GET /v1/info: the model card a client needs (image size, action dim and names, horizon, checkpoint)."""

from __future__ import annotations

from typing import TypeVar

from cape_client.wire import ActionContract, Batching, InfoResponse, PlanDefaults, ServerLimits
from fastapi import APIRouter, Request
from pydantic import BaseModel

import cape
from cape import threads
from cape.model import CapeModel
from cape.plan.cem import DEFAULTS
from service.bridge import V1Route, settings_of, worker_of
from service.errors import ERRORS
from service.settings import Settings

M = TypeVar("M", bound=BaseModel)
router = APIRouter(prefix="/v1", tags=["info"], route_class=V1Route, responses=ERRORS)  # checks key, readiness


@router.get("/info", response_model=InfoResponse, summary="Model card and server limits")
async def info(request: Request) -> InfoResponse:
    engine, s = worker_of(request).engine, settings_of(request)
    assert engine is not None  # require_ready ran first
    cfg = engine.model.config
    checkpoint = getattr(engine.model, "checkpoint_info", None)
    return InfoResponse(
        encoder=cfg.encoder, image_size=cfg.image_size, action_dim=cfg.action_dim,
        action_names=list(cfg.action_names), horizon=cfg.horizon,
        checkpoint_sha256=checkpoint.sha256 if checkpoint else "", model=cfg.name, embedding_dim=cfg.proj_dim,
        parameters=engine.parameters, device=s.device, dtype=s.dtype_choice.dtype,
        dtype_reason=s.dtype_choice.reason, threads=threads.describe(s.threads), version=cape.__version__,
        defaults=PlanDefaults(horizon=min(s.default_horizon, cfg.horizon), samples=s.default_samples,
                              iterations=s.default_iterations, elites=s.default_elites),
        default_space=s.default_space, default_cost=DEFAULTS.cost,
        limits=from_settings(ServerLimits, s), batching=from_settings(Batching, s),
        action_mean=engine.model.action_mean.tolist(), action_std=engine.model.action_std.tolist(),
        action_contract=_contract(engine.model), recent_plan_ms=worker_of(request).recent_plan_ms.summary())


def _contract(model: CapeModel) -> ActionContract | None:
    c = model.action_contract
    return None if c is None else ActionContract(names=list(model.config.action_names), **c.to_dict())


def from_settings(model: type[M], settings: Settings) -> M:
    """The settings of the same names as the model's fields (CAPE_MAX_SAMPLES -> limits.max_samples)."""
    return model(**{k: getattr(settings, k) for k in model.model_fields})
