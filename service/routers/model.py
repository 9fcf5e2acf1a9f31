"""POST /v1/encode, /v1/predict, /v1/retrieve: the model's building blocks, batched by the worker."""

from __future__ import annotations

from cape_client.wire import (
    EncodeRequest,
    EncodeResponse,
    PredictRequest,
    PredictResponse,
    RetrieveRequest,
    RetrieveResponse,
)
from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool

from service.deps import BODY_ERRORS, ERRORS, V1Route, model_config, run_job, settings_of
from service.validation import encode_job, predict_job, retrieve_job

# V1Route checks the key, readiness and admission before FastAPI reads the body.
router = APIRouter(prefix="/v1", tags=["model"], route_class=V1Route, responses={**ERRORS, **BODY_ERRORS})


@router.post("/encode", response_model=EncodeResponse, summary="Projected state tokens of images")
async def encode(body: EncodeRequest, request: Request) -> EncodeResponse:
    job = await run_in_threadpool(encode_job, body, model_config(request), settings_of(request))
    return EncodeResponse(**await run_job(request, job))


@router.post("/predict", response_model=PredictResponse,
             summary="Projected predictions of action sequences, and their cost to a goal")
async def predict(body: PredictRequest, request: Request) -> PredictResponse:
    job = await run_in_threadpool(predict_job, body, model_config(request), settings_of(request))
    return PredictResponse(**await run_job(request, job))


@router.post("/retrieve", response_model=RetrieveResponse,
             summary="Rank candidate images by how well they match the predicted future")
async def retrieve(body: RetrieveRequest, request: Request) -> RetrieveResponse:
    job = await run_in_threadpool(retrieve_job, body, model_config(request), settings_of(request))
    return RetrieveResponse(**await run_job(request, job))
