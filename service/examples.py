"""Example answers for the OpenAPI page, one per response model (the requests' examples live on the wire models).

Taken from the demo model's real answers (PushT, 2-D relative pusher moves in px) and shortened; the test
suite checks that each one is a valid instance of its model, so an example cannot drift from the contract.
"""

from __future__ import annotations

from typing import Any

from cape_client.wire import (
    EncodeResponse,
    HealthResponse,
    InfoResponse,
    ModelsResponse,
    PlanResponse,
    PredictResponse,
    ReadyResponse,
    RetrieveResponse,
    ServerLimits,
)
from pydantic import BaseModel

from cape.plan.cem import DEFAULTS
from service.settings import Settings

_PLAN = [[12.4, -3.1], [8.0, 1.6], [0.9, 4.2], [-2.5, 3.0], [-1.2, 0.4]]

RESPONSE_EXAMPLES: dict[type[BaseModel], dict[str, Any]] = {
    PlanResponse: {
        "actions": _PLAN[:1], "plan": _PLAN, "cost": 0.0412, "costs": [0.118, 0.073, 0.052, 0.0412],
        "timing_ms": {"decode": 0.9, "queue": 0.3, "encode": 2.1, "plan": 611.5, "total": 615.2},
        "seed": 0, "horizon": 5, "batch_size": 1},
    EncodeResponse: {"embeddings": [[0.12, -0.05, 0.31, 0.94]]},
    PredictResponse: {"predictions": [[[0.11, 0.02, 0.99], [0.09, 0.05, 0.99]], [[0.15, -0.1, 0.98],
                                                                                 [0.2, -0.12, 0.97]]],
                      "costs": [0.053, 0.087]},
    RetrieveResponse: {"results": [{"index": 1, "score": 0.962}]},
    InfoResponse: {
        "encoder": "conv", "image_size": 64, "action_dim": 2, "action_names": ["dx", "dy"], "horizon": 5,
        "checkpoint_sha256": "b330e4f75dcfce83bb42176e3247b7225545d6493dc0da060ecbc780c38296fc", "model": "demo",
        "embedding_dim": 128, "parameters": 1834720, "device": "cpu", "dtype": "fp32", "version": "0.1.0",
        "defaults": {k: getattr(DEFAULTS, k) for k in ("horizon", "samples", "iterations", "elites")},
        "default_space": DEFAULTS.space, "default_cost": DEFAULTS.cost,
        "limits": {k: Settings.model_fields[k].default for k in ServerLimits.model_fields},  # the defaults
        "batching": {"max_batch": 8, "max_wait_ms": 5.0, "queue_size": 64},
        "action_mean": [0.116, 0.221], "action_std": [33.84, 34.36],
        "action_contract": {"names": ["dx", "dy"], "units": "px", "relative": True, "hold_steps": 5, "fps": 2.0,
                            "low": [-80.0, -80.0], "high": [80.0, 80.0], "frame_size": [96, 96]},
        "recent_plan_ms": {"count": 100.0, "p50": 612.0, "p95": 890.5, "last": 615.2}, "name": "pusht"},
    HealthResponse: {"status": "ok"},
    ReadyResponse: {"status": "ready", "detail": None},
}
RESPONSE_EXAMPLES[ModelsResponse] = {"default": "pusht", "models": [
    {"name": "pusht", "default": True, "info": RESPONSE_EXAMPLES[InfoResponse]}]}
READY_LOADING = {"status": "loading", "detail": None}  # /readyz's 503 answer
METRICS = ('# TYPE cape_plans_total counter\ncape_plans_total 42.0\n'
           '# TYPE cape_queue_depth gauge\ncape_queue_depth 0.0\n')
