"""Schemathesis against a real server's /openapi.json: every operation, generated requests, no 5xx (slow).

Four sources of cases per operation: the spec's own examples; schema-valid bodies (positive); the same bodies
with real PushT PNGs in the image fields, so the knobs (horizon, samples, bounds, warm_start, k, ...) reach the
decoder and the model instead of stopping at an undecodable image; and schema-violating ones (negative). Each
answer goes through schemathesis' checks: no 5xx, a documented status, content type and headers, and the body
valid against the documented schema of its status. Bounded by MAX_EXAMPLES per source and TIME_BUDGET_S in all.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import CheckFunction
from schemathesis.specs.openapi.checks import negative_data_rejection, positive_data_acceptance

from tests.service.conftest import server_settings
from tests.support.live import LiveServer

pytestmark = [pytest.mark.slow, pytest.mark.integration]

MAX_EXAMPLES = 60  # per operation and source: 9 operations x 4 sources -> up to ~1,400 requests
TIME_BUDGET_S = 180.0  # the whole run; cases generated after it are not sent (counted as skipped)
IMAGE_FIELDS = ("image", "goal", "images", "candidates")
# positive_data_acceptance expects every schema-valid body to be accepted; a JSON schema cannot say "a string
# that decodes as a PNG" or "horizon <= the model's", so schema-valid bodies get documented 400/413/422s.
EXCLUDED_CHECKS: list[CheckFunction] = [positive_data_acceptance]


def excluded_checks(case: Any) -> list[CheckFunction]:
    """EXCLUDED_CHECKS, and negative_data_rejection for multipart bodies the wire cannot tell from valid ones.

    In multipart/form-data a list is one part per item: `horizon: []` sends no part (an unset knob, server
    default) and `horizon: [3]` sends the same bytes as `horizon: 3`, so the server rightly accepts them."""
    multipart = case.media_type == "multipart/form-data" and isinstance(case.body, dict)
    if multipart and any(isinstance(v, list) and len(v) <= 1 for v in case.body.values()):
        return [*EXCLUDED_CHECKS, negative_data_rejection]
    return EXCLUDED_CHECKS


@dataclass
class Tally:
    """What the run sent and got: statuses per operation, failures with their reproduction, cases skipped."""

    deadline: float
    statuses: Counter[tuple[str, int]] = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)
    skipped: int = 0
    empty: list[str] = field(default_factory=list)  # sources with no case (negative GETs without parameters)

    @property
    def sent(self) -> int:
        return sum(self.statuses.values())

    def count(self, status: int) -> int:
        return sum(n for (_, s), n in self.statuses.items() if s == status)

    def server_errors(self) -> int:
        return sum(n for (_, s), n in self.statuses.items() if s >= 500 and s != 503)


@pytest.fixture(scope="module")
def fuzz_server(tiny_checkpoint: Path) -> Iterator[LiveServer]:
    """A deep queue and no refusal pacing: admission must not turn the fuzzer's requests into 503s."""
    live = LiveServer(server_settings(tiny_checkpoint, queue_size=4096, refusal_delay_s=0,
                                      request_timeout_s=120, access_log=False)).start()
    yield live
    live.stop()


def with_real_images(image: str) -> Callable[[Any], Any]:
    """Replace the generated strings of the image fields by a real PNG (lists keep their length)."""
    def fill(case: Any) -> Any:
        if isinstance(case.body, dict):
            for name in IMAGE_FIELDS:
                value = case.body.get(name)
                if isinstance(value, str):
                    case.body[name] = image
                elif isinstance(value, list):
                    case.body[name] = [image] * len(value)
        return case
    return fill


def strategies(operation: Any, image: str) -> dict[str, st.SearchStrategy]:
    positive = operation.as_strategy(generation_mode=GenerationMode.POSITIVE)
    found = {"positive": positive, "real-images": positive.map(with_real_images(image)),
             "negative": operation.as_strategy(generation_mode=GenerationMode.NEGATIVE)}
    examples = operation.get_strategies_from_examples()
    if examples:
        found["examples"] = st.one_of(examples)
    return found


def run_source(strategy: st.SearchStrategy, session: requests.Session, url: str, tally: Tally) -> None:
    """Send up to MAX_EXAMPLES cases; failures are recorded, not raised (no shrinking: the run stays bounded)."""
    @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def send(case: Any) -> None:
        if time.monotonic() > tally.deadline:
            tally.skipped += 1
            return
        response = case.call(base_url=url, session=session, timeout=120)
        tally.statuses[(case.operation.label, response.status_code)] += 1
        try:
            case.validate_response(response, excluded_checks=excluded_checks(case), transport_kwargs={"base_url": url})
        except BaseExceptionGroup as exc:  # schemathesis' FailureGroup: its report holds a curl reproduction
            tally.failures.append(f"{case.operation.label} {case.body!r:.300}: {exc}")

    send()


def test_fuzz_every_operation_gives_no_server_error_and_conforms(fuzz_server, b64):
    schema = schemathesis.openapi.from_url(f"{fuzz_server.url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) == 10  # /v1/models included
    tally = Tally(deadline=time.monotonic() + TIME_BUDGET_S)
    with requests.Session() as session:
        for operation in operations:
            for source, strategy in strategies(operation, b64[0]).items():
                try:
                    run_source(strategy, session, fuzz_server.url, tally)
                except Unsatisfiable:  # nothing to violate: no parameters and no body
                    tally.empty.append(f"{operation.label} {source}")
    print(f"\nfuzz: {tally.sent} cases sent, {tally.skipped} skipped, {tally.server_errors()} 5xx, "
          f"{tally.count(503)} 503, no cases from {tally.empty}; status counts {sorted(tally.statuses.items())}")
    assert tally.server_errors() == 0, tally.statuses
    assert not tally.failures, "\n".join(tally.failures[:5])
    assert tally.count(503) == 0
    assert tally.sent >= 300  # the run reached far enough to mean something
    # The real images reached the model: some generated requests were planned, encoded, predicted.
    assert {op for (op, s) in tally.statuses if s == 200} >= {"POST /v1/plan", "POST /v1/encode"}
    assert fuzz_server.metric("cape_requests_total", status="500") == 0
