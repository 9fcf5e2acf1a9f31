"""service.jobs: each job type names its kind, its wire answer and its engine method; routes derive the kind
they queue from their response_model (no hand-kept table), and Engine.run dispatches by the kind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from cape_client.wire import EncodeRequest, EncodeResponse, InfoResponse
from fastapi.routing import APIRoute

from cape import CapeConfig, load_checkpoint
from service.bridge import V1Route
from service.engine import Engine
from service.jobs import EncodeJob, Job, job_kind, job_types
from service.metrics import Metrics
from service.routers import routers
from tests.service.conftest import server_settings
from tests.support.pngs import encode_png, to_b64

# What the hand-kept JOB_KINDS table of service/deps.py said before the kinds were derived.
QUEUED = {"/v1/plan": "plan", "/v1/plan/form": "plan", "/v1/encode": "encode", "/v1/predict": "predict",
          "/v1/retrieve": "retrieve"}


def test_every_job_type_has_a_kind_an_answer_a_builder_and_an_engine_method():
    assert {t.kind for t in job_types()} == {"plan", "encode", "predict", "retrieve"}
    for t in job_types():
        assert callable(getattr(Engine, f"{t.kind}_batch", None)), f"Engine.{t.kind}_batch is missing"
        assert t.build.__func__ is not Job.build.__func__, f"{t.__name__}.build is not written"
        assert job_kind(t.response) == t.kind
    assert len({t.response for t in job_types()}) == len(job_types())  # one job per answer: the kind is unique


def test_routes_queue_the_job_of_their_response_model():
    routes = [r for router in routers() for r in router.routes if isinstance(r, APIRoute)]
    assert {r.path: k for r in routes if (k := job_kind(r.response_model))} == QUEUED
    assert {r.path: r.kind for r in routes if isinstance(r, V1Route) and r.kind} == QUEUED  # what admission uses
    assert job_kind(InfoResponse) is None  # /v1/info runs no job


def test_engine_run_dispatches_by_kind_to_the_same_answer(tiny_checkpoint: Path):
    cfg = CapeConfig.preset("tiny")
    engine = Engine(load_checkpoint(tiny_checkpoint), goal_cache_size=4, metrics=Metrics())
    frame = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    job = EncodeJob.build(EncodeRequest(images=[to_b64(encode_png(frame))]), cfg, server_settings(tiny_checkpoint))
    [answer] = engine.run([job])
    assert isinstance(answer, EncodeResponse)
    assert answer == engine.encode_batch([job])[0]
