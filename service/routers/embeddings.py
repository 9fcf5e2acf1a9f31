"""POST /v1/encode, /v1/predict, /v1/retrieve: the model's embeddings (state tokens, predictions, a ranking of
candidates by them), batched by the worker."""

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

from service.bridge import V1Route, answer
from service.errors import BODY_ERRORS, ERRORS
from service.jobs import EncodeJob, PredictJob, RetrieveJob

# V1Route checks the key, readiness and admission before FastAPI reads the body. The tag names the generated
# clients' module (api.model.encode): it stays "model".
router = APIRouter(prefix="/v1", tags=["model"], route_class=V1Route, responses={**ERRORS, **BODY_ERRORS})


@router.post("/encode", response_model=EncodeResponse, summary="Projected state tokens of images")
async def encode(body: EncodeRequest, request: Request) -> EncodeResponse:
    return await answer(request, EncodeJob, body)


@router.post("/predict", response_model=PredictResponse,
             summary="Projected predictions of action sequences, and their cost to a goal")
async def predict(body: PredictRequest, request: Request) -> PredictResponse:
    return await answer(request, PredictJob, body)


@router.post("/retrieve", response_model=RetrieveResponse,
             summary="Rank candidate images by how well they match the predicted future")
async def retrieve(body: RetrieveRequest, request: Request) -> RetrieveResponse:
    return await answer(request, RetrieveJob, body)
