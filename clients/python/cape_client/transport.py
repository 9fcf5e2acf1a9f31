"""What to do with each attempt's outcome: retry (and after how long), return, or raise.

Retried: connection failures (refused, reset, closed without an answer: a replica restarting) and
503/429 answers (the server's queue is full or the model is still loading), honouring Retry-After.
Every endpoint is free of side effects, so a retried request is safe. Not retried: read timeouts (the
caller's deadline has passed; retrying would only add load) and every other error status.
"""

from __future__ import annotations

import email.utils
import random
import time
from dataclasses import dataclass

import httpx

from cape_client.errors import CapeAPIError, CapeClientError, CapeConnectionError, CapeTimeoutError
from cape_client.wire import ErrorBody

RETRY_STATUSES = frozenset({429, 503})
# Transport errors where the request was not processed (or its answer was lost with the connection).
_RETRYABLE = (httpx.ConnectError, httpx.ConnectTimeout, httpx.RemoteProtocolError, httpx.ReadError,
              httpx.WriteError)
Outcome = httpx.Response | httpx.TransportError


# How long a call keeps retrying by default: a restarted server (kill -9, SIGTERM, a redeploy) is listening
# and loading again within seconds, and ready within ~5-10 s; 30 s rides that out with room to spare.
DEFAULT_RETRY_FOR_S = 30.0


@dataclass(frozen=True)
class RetryPolicy:
    """Retry for up to `retry_for` seconds in all (from the first attempt), and at most `retries` extra attempts
    (None: as many as fit); exponential backoff from `backoff` seconds, capped at `max_backoff`."""

    retries: int | None = None
    backoff: float = 0.25
    max_backoff: float = 8.0
    max_retry_after: float = 60.0  # a server asking for longer than this is treated as asking for this
    retry_for: float = DEFAULT_RETRY_FOR_S

    def __post_init__(self) -> None:
        if (self.retries is not None and self.retries < 0) or min(self.backoff, self.max_backoff, self.retry_for) < 0:
            raise ValueError(f"retries, backoff, max_backoff and retry_for must be >= 0, got {self}")

    def delay(self, attempt: int, outcome: Outcome, elapsed_s: float = 0.0) -> float | None:
        """Seconds to wait before the next attempt, or None to stop (return or raise `outcome`).

        `elapsed_s`: since the first attempt; a wait that would end past `retry_for` is not taken."""
        if (self.retries is not None and attempt >= self.retries) or not _retryable(outcome):
            return None
        wait = self._wait(attempt, outcome)
        return None if elapsed_s + wait > self.retry_for else wait

    def _wait(self, attempt: int, outcome: Outcome) -> float:
        if isinstance(outcome, httpx.Response) and (after := retry_after(outcome)) is not None:
            return min(after, self.max_retry_after)
        # Jitter: many robots retrying a restarted server must not arrive in lockstep.
        return min(self.max_backoff, self.backoff * 2**attempt) * random.uniform(0.5, 1.0)


def _retryable(outcome: Outcome) -> bool:
    if isinstance(outcome, httpx.Response):
        return outcome.status_code in RETRY_STATUSES
    return isinstance(outcome, _RETRYABLE)


def retry_after(response: httpx.Response) -> float | None:
    """Retry-After as seconds: delta-seconds or an HTTP date; None when absent or unreadable."""
    value = response.headers.get("retry-after")
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def result_bytes(outcome: Outcome, url: str, attempts: int) -> bytes:
    """The answer body of a successful outcome; otherwise the matching CapeClientError is raised."""
    if isinstance(outcome, httpx.TimeoutException) and not isinstance(outcome, httpx.ConnectTimeout):
        raise CapeTimeoutError(f"{url}: no answer within the client timeout ({type(outcome).__name__})") \
            from outcome
    if isinstance(outcome, httpx.TransportError):
        raise CapeConnectionError(f"{url}: cannot reach the server after {attempts} attempt(s): {outcome!r}") \
            from outcome
    if outcome.is_success:
        return outcome.content
    raise api_error(outcome)


def api_error(response: httpx.Response) -> CapeClientError:
    """An error answer -> CapeAPIError with the server's code, message and field (or the raw text)."""
    rid = response.headers.get("x-request-id")
    try:
        detail = ErrorBody.model_validate_json(response.content).error
    except ValueError:  # not our error body (a proxy's HTML page, a plain-text 502)
        text = response.text.strip()[:300] or response.reason_phrase
        return CapeAPIError(response.status_code, f"http_{response.status_code}", text, None, rid)
    return CapeAPIError(response.status_code, detail.code, detail.message, detail.field, detail.request_id or rid)
