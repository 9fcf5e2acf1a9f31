"""Exceptions of the CAPE client. Everything the SDK raises on purpose is a `CapeClientError`.

- `CapeAPIError`: the server answered with an error status; `.status`, `.code`, `.message`, `.field` come
  from its `{"error": {...}}` body, so a robot log says what was wrong and where.
- `CapeConnectionError`: no answer at all (refused, reset) after the allowed retries.
- `CapeTimeoutError`: the server took longer than the client's timeout.
- `CapeRequestError`: the client refused to send a request it could check locally (bad image, bad shape).

The builtin bases (ConnectionError, TimeoutError, ValueError) let generic handlers catch them too.
"""

from __future__ import annotations


class CapeClientError(Exception):
    """Base class of every error the CAPE client raises on purpose."""


class CapeAPIError(CapeClientError):
    """An error answer from the server (4xx/5xx), with the server's code, message and offending field."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None,
                 request_id: str | None = None) -> None:
        self.status, self.code, self.message, self.field, self.request_id = status, code, message, field, request_id
        where = f" [field {field}]" if field else ""
        rid = f" (request id {request_id})" if request_id else ""
        super().__init__(f"HTTP {status} {code}: {message}{where}{rid}")


class CapeConnectionError(CapeClientError, ConnectionError):
    """The server could not be reached (after retries)."""


class CapeTimeoutError(CapeClientError, TimeoutError):
    """The server did not answer within the client's timeout."""


class CapeRequestError(CapeClientError, ValueError):
    """A request the client could check and refuse before sending; `.field` names the argument."""

    def __init__(self, message: str, field: str | None = None) -> None:
        self.message, self.field = message, field
        super().__init__(f"{message} [field {field}]" if field else message)
