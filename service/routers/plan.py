"""POST /v1/plan: JSON with base64 images, or multipart (files `image` and `goal`) for curl users."""

from __future__ import annotations

import base64
import json
from typing import Any

from cape_client.wire import PlanRequest, PlanResponse
from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from service.auth import require_api_key
from service.deps import ERRORS, elapsed_ms, model_config, require_ready, run_job, settings_of
from service.errors import ApiError, body_validation_error
from service.validation import plan_job

router = APIRouter(prefix="/v1", tags=["plan"], dependencies=[Depends(require_api_key), Depends(require_ready)])
_JSON_FIELDS = ("warm_start", "bounds")  # multipart form fields that carry nested values as JSON text
_MAX_FORM_PART = 1024 * 1024

_FORM_SCHEMA = {"type": "object", "required": ["image", "goal"], "properties": {
    "image": {"type": "string", "format": "binary", "description": "current camera frame, PNG or JPEG"},
    "goal": {"type": "string", "format": "binary", "description": "goal image, PNG or JPEG"},
    **{k: {"type": "integer"} for k in ("horizon", "samples", "iterations", "elites", "steps", "seed")},
    "warm_start": {"type": "string", "description": "JSON text: H x A raw units"},
    "bounds": {"type": "string", "description": 'JSON text: {"low": [...], "high": [...]}'},
    "cost": {"type": "string", "enum": ["final", "all"]},
    "space": {"type": "string", "enum": ["latent", "projected"]}}}
OPENAPI = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": {"$ref": "#/components/schemas/PlanRequest"}},
    "multipart/form-data": {"schema": _FORM_SCHEMA}}}}


@router.post("/plan", response_model=PlanResponse, responses=ERRORS, openapi_extra=OPENAPI,
             summary="Plan actions from an image towards a goal image (CEM, batched across requests)")
async def plan(request: Request) -> PlanResponse:
    req = await _parse(request)
    settings = settings_of(request)
    t0 = elapsed_ms(request)
    job = await run_in_threadpool(plan_job, req, model_config(request), settings)  # image decoding: off the loop
    decode_ms = elapsed_ms(request) - t0
    result = await run_job(request, "plan", job)
    result["timing_ms"].update(decode=decode_ms, total=elapsed_ms(request))
    return PlanResponse(**result)


async def _parse(request: Request) -> PlanRequest:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "multipart/form-data":
        data = await _form(request)
    elif ctype in ("", "application/json") or ctype.endswith("+json"):
        data = await _json(request)
    else:
        raise ApiError(415, "unsupported_media_type", f"Content-Type {ctype!r}: send application/json or "
                       "multipart/form-data", "Content-Type")
    try:
        return PlanRequest.model_validate(data)
    except ValidationError as exc:
        raise body_validation_error(exc) from exc


async def _json(request: Request) -> Any:
    raw = await request.body()
    if not raw:
        raise ApiError(422, "invalid_request", "empty body: send a JSON object with image and goal", "body")
    try:
        return json.loads(raw)
    except (ValueError, RecursionError) as exc:  # RecursionError: absurdly deep nesting
        raise ApiError(400, "malformed_json", f"malformed JSON body: {exc}", "body") from exc


async def _form(request: Request) -> dict[str, Any]:
    form = await request.form(max_files=4, max_fields=32, max_part_size=_MAX_FORM_PART)
    try:
        data: dict[str, Any] = {}
        for key, value in form.multi_items():
            if key in data:
                raise ApiError(422, "invalid_request", f"form field {key!r} given more than once", key)
            data[key] = await _form_value(key, value)
        return data
    finally:
        await form.close()


async def _form_value(key: str, value: UploadFile | str) -> Any:
    if isinstance(value, UploadFile):  # a file: its bytes become the base64 string the JSON path carries
        return base64.b64encode(await value.read()).decode("ascii")
    if key in _JSON_FIELDS:
        try:
            return json.loads(value)
        except ValueError as exc:
            raise ApiError(422, "invalid_request", f"form field {key!r} must be JSON text ({exc})", key) from exc
    return value
