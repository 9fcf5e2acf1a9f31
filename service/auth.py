"""Optional API keys: `Authorization: Bearer <key>` (or openpi's `Api-Key <key>`), compared in constant time. No
keys = open server."""

from __future__ import annotations

import hmac

from fastapi.security import HTTPBearer
from starlette.requests import HTTPConnection

from service.errors import ApiError

# Declares `Authorization: Bearer <key>` in OpenAPI, so /docs and generated clients send it; require_api_key
# does the check, and decides whether a key is needed at all.
API_KEY = HTTPBearer(auto_error=False, scheme_name="bearer",
                     description="an API key from CAPE_API_KEYS; not needed when the server has none")


# `Authorization: <scheme> <key>`: Bearer, or Api-Key (the header openpi-client sends).
_SCHEMES = frozenset({"bearer", "api-key"})


def presented_key(request: HTTPConnection) -> str | None:
    """The key of `Authorization: Bearer <key>` (or `Api-Key <key>`), or None."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    return token.strip() or None if scheme.lower() in _SCHEMES else None


def require_api_key(request: HTTPConnection) -> None:
    """Checked by every /v1 route before its body is read (service.bridge.V1Route); health and metrics are open."""
    keys: list[str] = request.app.state.settings.api_keys
    if not keys:
        return
    token = presented_key(request)
    if token is None or not _matches(token, keys):
        raise ApiError(401, "unauthorized", "missing or invalid API key (send Authorization: Bearer <key>)",
                       "Authorization", headers={"WWW-Authenticate": "Bearer"})


def _matches(token: str, keys: list[str]) -> bool:
    # Compare against every key without stopping early, so timing does not reveal which one nearly matched.
    given = token.encode()
    found = False
    for key in keys:
        found |= hmac.compare_digest(given, key.encode())
    return found
