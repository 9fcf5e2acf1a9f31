"""POST /v1/plan: JSON with base64 images. POST /v1/plan/form: multipart (files `image` and `goal`) for curl.

One content type per documented operation: OpenAPI generators mishandle a body with two (openapi-python-client
#1451 writes a client that fails at import). /v1/plan still parses multipart too, for clients written before
/v1/plan/form existed; the spec does not advertise it.
"""

from __future__ import annotations

import base64
import json
from typing import Any, Literal, get_args

from cape_client.wire import ImageField, PlanRequest, PlanResponse
from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo
from starlette.datastructures import UploadFile

from service.bridge import V1Route, elapsed_ms, engine_of, run_job, settings_of, worker_of
from service.errors import BODY_ERRORS, ERRORS, ApiError, body_validation_error, error_responses
from service.jobs import PlanJob
from service.validation import check_json_values

Body = Literal["json", "multipart"]
# V1Route checks the key, readiness and admission before the body is read.
router = APIRouter(prefix="/v1", tags=["plan"], route_class=V1Route,
                   responses={**ERRORS, **BODY_ERRORS, **error_responses(415)})
_MAX_FORM_PART = 1024 * 1024
_JSON_HINT = "send application/json (image files: multipart/form-data to /v1/plan/form)"
_FORM_HINT = "send multipart/form-data (base64 images in JSON: application/json to /v1/plan)"
_SUMMARY = "Plan actions from an image towards a goal image (CEM, batched across requests)"


def file_fields(model: type[BaseModel]) -> list[str]:
    """The image fields (wire.ImageField, also `Image | None`): multipart parts carry them as files, whose bytes
    become the base64 strings of the JSON body."""
    def is_image(f: FieldInfo) -> bool:
        return ImageField in f.metadata or any(ImageField in getattr(a, "__metadata__", ())
                                               for a in get_args(f.annotation))

    return [k for k, f in model.model_fields.items() if is_image(f)]


def json_fields(model: type[BaseModel]) -> list[str]:
    """Fields whose values nest (lists, objects): a multipart part carries them as JSON text."""
    props = model.model_json_schema()["properties"]
    return [k for k, v in props.items() if _non_null(v).get("type", "object") in ("array", "object")]


def form_schema(model: type[BaseModel] = PlanRequest) -> dict[str, Any]:
    """`model` as multipart parts, derived from its JSON schema: the images as files, nested values as JSON
    text, the rest as they are. Every field is a part; unset parts take server defaults."""
    props, files, nested = model.model_json_schema()["properties"], file_fields(model), json_fields(model)
    parts = {name: _form_part(prop, model.model_fields[name].description or name,
                              "file" if name in files else "json" if name in nested else "value")
             for name, prop in props.items()}
    return {"type": "object", "title": f"{model.__name__.removesuffix('Request')}Form",
            "required": [k for k, f in model.model_fields.items() if f.is_required()], "properties": parts,
            "description": f"{model.__name__} as multipart/form-data (curl -F): unset parts take server defaults."}


def _form_part(prop: dict[str, Any], what: str, kind: Literal["file", "json", "value"]) -> dict[str, Any]:
    part = _non_null(prop)
    if kind == "file":
        part = {"type": "string", "format": "binary", "description": f"{what}, a PNG or JPEG file"}
    elif kind == "json":
        part = {"type": "string", "description": f"JSON text: {what}"}
    return {**part, **({"title": prop["title"]} if "title" in prop else {})}


def _non_null(prop: dict[str, Any]) -> dict[str, Any]:
    """`X | None` (anyOf [X, null]) -> X: an unset form part is simply absent."""
    branches = [b for b in prop.get("anyOf", [prop]) if b.get("type") != "null"]
    return {**branches[0], **{k: v for k, v in prop.items() if k in ("description", "title")}}


_FILES, _JSON_FIELDS = frozenset(file_fields(PlanRequest)), frozenset(json_fields(PlanRequest))


def _body(ctype: str, schema: str) -> dict[str, Any]:
    return {"requestBody": {"required": True, "content": {ctype: {"schema": {
        "$ref": f"#/components/schemas/{schema}"}}}}}


@router.post("/plan", response_model=PlanResponse, openapi_extra=_body("application/json", "PlanRequest"),
             summary=_SUMMARY)
async def plan(request: Request) -> PlanResponse:
    return await _plan(request, await _parse(request, ("json", "multipart")))


@router.post("/plan/form", response_model=PlanResponse, openapi_extra=_body("multipart/form-data", "PlanForm"),
             summary=f"{_SUMMARY}, from image files (multipart/form-data)")
async def plan_form(request: Request) -> PlanResponse:
    return await _plan(request, await _parse(request, ("multipart",)))


async def _plan(request: Request, req: PlanRequest) -> PlanResponse:
    t0, engine = elapsed_ms(request), engine_of(request, req.model)
    job = await run_in_threadpool(PlanJob.build, req, engine.model.config, settings_of(request))  # off the loop
    decode_ms = elapsed_ms(request) - t0
    result = await run_job(request, job, engine.name)
    result.timing_ms.update(decode=decode_ms, total=elapsed_ms(request))
    return result


def _kind(ctype: str) -> Body | None:
    if ctype == "multipart/form-data":
        return "multipart"
    if ctype in ("", "application/json") or ctype.endswith("+json"):
        return "json"
    return None


async def _parse(request: Request, accepted: tuple[Body, ...]) -> PlanRequest:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    kind = _kind(ctype)
    if kind not in accepted:
        hint = _JSON_HINT if "json" in accepted else _FORM_HINT
        raise ApiError(415, "unsupported_media_type", f"Content-Type {ctype!r}: {hint}", "Content-Type")
    data = await (_form(request) if kind == "multipart" else _json(request))
    try:
        return await run_in_threadpool(PlanRequest.model_validate, data)  # off the loop, like the parse
    except ValidationError as exc:
        raise body_validation_error(exc) from exc


async def _json(request: Request) -> Any:
    if not await request.body():
        raise ApiError(422, "invalid_request", "empty body: send a JSON object with image and goal", "body")
    return await request.json()  # service.bridge.BodyRequest: malformed JSON is 400 malformed_json


async def _form(request: Request) -> dict[str, Any]:
    form = await request.form(max_files=4, max_fields=32, max_part_size=_MAX_FORM_PART)
    try:
        data: dict[str, Any] = {}
        for key, value in form.multi_items():
            if key in data:
                raise ApiError(422, "invalid_request", f"form field {key!r} given more than once", key)
            data[key] = await _form_value(key, value, worker_of(request).max_json_values)
        return data
    finally:
        await form.close()


async def _form_value(key: str, value: UploadFile | str, max_values: int | None) -> Any:
    if isinstance(value, UploadFile):  # a file: its bytes become the base64 string the JSON path carries
        return base64.b64encode(await value.read()).decode("ascii")
    if key in _JSON_FIELDS:
        if max_values is not None:
            check_json_values(value, max_values, key)
        try:
            return json.loads(value)
        except (ValueError, RecursionError) as exc:  # RecursionError: absurdly deep nesting
            raise ApiError(422, "invalid_request", f"form field {key!r} must be JSON text ({exc})", key) from exc
    return value
