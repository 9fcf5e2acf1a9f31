"""Error answers: every client mistake is a 4xx `{"error": {"code", "message", "field"}}` (an `ErrorBody`),
and the OpenAPI documentation of each error a route can give.

Unexpected exceptions never reach the wire as tracebacks: `service.middleware` logs them and answers a
plain 500 (it sits outside every route, so it also catches what the handlers here do not).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cape_client.wire import ErrorBody, ErrorDetail
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from cape.errors import CapeInputError

_STATUS_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
                 405: "method_not_allowed", 413: "body_too_large", 415: "unsupported_media_type",
                 422: "invalid_request", 429: "too_many_requests", 503: "unavailable", 504: "timeout"}


# Each error answer the routes can give: (description, an example's code, message and field).
_ERROR_DOCS: dict[int, tuple[str, str, str, str | None]] = {
    400: ("malformed body", "malformed_json", "malformed JSON body: Expecting value: line 1 column 10 (char 9)",
          "body"),
    401: ("missing or wrong API key (only when the server has keys)", "unauthorized",
          "missing or invalid API key (send Authorization: Bearer <key>)", "Authorization"),
    404: ("no such path (or, code unknown_model, no such served model: GET /v1/models)", "not_found", "Not Found",
          None),
    405: ("the path exists, the method does not", "method_not_allowed", "Method Not Allowed", None),
    413: ("body or image above the limits", "body_too_large",
          "request body (Content-Length 40000000) exceeds the server limit max_body_bytes=33554432", "body"),
    415: ("a Content-Type this route does not parse", "unsupported_media_type",
          "Content-Type 'text/plain': send application/json", "Content-Type"),
    422: ("invalid field (the body names it)", "invalid_request",
          "samples: Input should be greater than or equal to 1", "samples"),
    503: ("not ready, the queue full, or the estimated wait beyond the deadline (Retry-After)", "not_ready",
          "the model is still loading; retry shortly", None),
    504: ("the request's deadline passed", "timeout", "the request took longer than request_timeout_s=30.0", None),
}


def error_body(code: str, message: str, field: str | None = None, request_id: str | None = None) -> ErrorBody:
    return ErrorBody(error=ErrorDetail(code=code, message=message, field=field, request_id=request_id))


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries for `statuses`: the ErrorBody schema and an example answer."""
    return {s: error_response_doc(s) for s in statuses}


def error_response_doc(status: int) -> dict[str, Any]:
    description, code, message, field = _ERROR_DOCS[status]
    example = error_body(code, message, field, "5f0c2a7e9b1d4c3e").model_dump()
    return {"model": ErrorBody, "description": description, "content": {"application/json": {"example": example}}}


# What every /v1 route can answer (the API key, readiness), what a route that names a served model adds (404
# unknown_model), and what routes with a body that queue a job add (each names a model in its body).
# GET /v1/info has no body and runs no job, so it answers neither 400/413/422 nor 504.
ERRORS = error_responses(401, 503)
MODEL_ERRORS = error_responses(404)
BODY_ERRORS = {**MODEL_ERRORS, **error_responses(400, 413, 422, 504)}


class ApiError(StarletteHTTPException):
    """A deliberate error answer. An HTTPException subclass, so FastAPI re-raises it unchanged even from
    inside body parsing (where the streamed body-size check fires)."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(status_code=status, detail=message, headers=headers)
        self.code, self.message, self.field = code, message, field


def error_response(request: Request | None, status: int, code: str, message: str, field: str | None = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    body = error_body(code, message, field, _request_id(request))
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)


def field_path(loc: Sequence[Any]) -> str:
    """("body", "actions", 0, 1) -> "actions.0.1"; the body itself (malformed JSON) -> "body"."""
    parts = [str(p) for p in loc if p != "body"]
    if not parts or (len(loc) == 2 and loc[0] == "body" and isinstance(loc[1], int)):
        return "body"
    return ".".join(parts)


def body_validation_error(exc: ValidationError) -> RequestValidationError:
    """A pydantic error from validating a hand-parsed body, shaped like FastAPI's own."""
    return RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()])


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    return error_response(request, exc.status_code, exc.code, exc.message, exc.field, exc.headers)


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = _STATUS_CODES.get(exc.status_code, "error")
    field = "body" if exc.status_code in (400, 413) else None  # unparseable multipart and the like
    return error_response(request, exc.status_code, code, str(exc.detail), field, exc.headers)


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    error = validation_api_error(exc.errors())
    return error_response(request, error.status_code, error.code, error.message, error.field)


def validation_api_error(errors: Sequence[Any]) -> ApiError:
    """pydantic's errors (locations from the body, with or without a leading "body") -> the one 4xx: 400
    malformed_json for unparseable JSON, else 422 naming the first field."""
    first = errors[0] if errors else {"loc": ("body",), "msg": "invalid request", "type": ""}
    field = field_path(first.get("loc", ("body",)))
    if first.get("type") == "json_invalid":
        reason = (first.get("ctx") or {}).get("error", "cannot parse")
        return ApiError(400, "malformed_json", f"malformed JSON body: {reason}", "body")
    message = f"{field}: {first.get('msg')}"
    if len(errors) > 1:
        message += f" (and {len(errors) - 1} more errors)"
    return ApiError(422, "invalid_request", message, field)


async def _cape_input_error(request: Request, exc: CapeInputError) -> JSONResponse:
    error = input_api_error(exc)
    return error_response(request, error.status_code, error.code, error.message, error.field)


def input_api_error(exc: CapeInputError) -> ApiError:
    """A library's input error (a bad shape, a value out of range) as the client's 422, naming its field."""
    return ApiError(422, "invalid_request", str(exc), exc.field)


def install(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(CapeInputError, _cape_input_error)  # type: ignore[arg-type]


def _request_id(request: Request | None) -> str | None:
    return None if request is None else request.scope.get("state", {}).get("request_id")
