"""A bounded loopback soak: 8 clients plan, encode and predict for SOAK_S against a server in its own process.

Every answer must be 200, or a documented 503 with Retry-After (counted, at most MAX_REFUSED_FRACTION); no
5xx. The server runs in a subprocess so its resident memory (VmRSS) is its own: sampled after WARMUP_S and at
the end, the growth must stay under MAX_RSS_GROWTH_MIB (a leak of one image per request would pass it within
seconds: 8 clients answer ~tens of requests per second).
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.integration]

SOAK_S = 120.0  # the whole run, warm-up included
WARMUP_S = 20.0  # allocator pools, torch's caches and the goal cache fill first: RSS is sampled after this
CLIENTS = 8
MAX_RSS_GROWTH_MIB = 50.0
MAX_REFUSED_FRACTION = 0.05
ROOT = Path(__file__).resolve().parents[2]
# The server of tests/support/live.py, in a child process: prints its URL, serves until stdin closes.
SERVE = """
import sys
from pathlib import Path
from tests.service.conftest import server_settings
from tests.support.live import LiveServer
live = LiveServer(server_settings(Path(sys.argv[1]), access_log=False)).start()
print(live.url, flush=True)
sys.stdin.read()
live.stop()
"""


class ServerProcess:
    def __init__(self, checkpoint: Path) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", SERVE, str(checkpoint)], cwd=ROOT, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert self.proc.stdout is not None
        self.url = self.proc.stdout.readline().strip()
        assert self.url.startswith("http://127.0.0.1:"), f"server did not start (exit {self.proc.poll()})"

    def rss_mib(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        raise AssertionError("no VmRSS in /proc status")

    def stop(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def server_process(tiny_checkpoint: Path) -> Iterator[ServerProcess]:
    server = ServerProcess(tiny_checkpoint)
    yield server
    server.stop()


def requests_for(info: dict[str, Any], b64: list[str]) -> list[tuple[str, dict[str, Any]]]:
    """One of each kind, with real PushT frames; the defaults of tests/service/conftest.py for the CEM knobs."""
    actions = [[[5.0 * (n - 4)] * info["action_dim"]] * info["horizon"] for n in range(8)]  # N=8 x H x A
    return [("/v1/plan", {"image": b64[0], "goal": b64[5]}),
            ("/v1/encode", {"images": b64[:2]}),
            ("/v1/predict", {"image": b64[1], "actions": actions, "goal": b64[6]})]


class Soak:
    """The clients' tally: answers per (path, status), and the 503s without a Retry-After."""

    def __init__(self, url: str, calls: list[tuple[str, dict[str, Any]]], end: float) -> None:
        self.url, self.calls, self.end = url, calls, end
        self.statuses: Counter[tuple[str, int]] = Counter()
        self.bare_503 = 0
        self.lock = threading.Lock()

    def client(self, index: int) -> None:
        with httpx.Client(base_url=self.url, timeout=90) as http:
            n = index
            while time.monotonic() < self.end:
                path, body = self.calls[n % len(self.calls)]
                self.answer(path, http.post(path, json=body))
                n += 1

    def answer(self, path: str, response: httpx.Response) -> None:
        with self.lock:
            self.statuses[(path, response.status_code)] += 1
            self.bare_503 += response.status_code == 503 and "retry-after" not in response.headers
        if response.status_code == 503:  # a polite client: wait as told (bounded: the soak is timed)
            time.sleep(min(float(response.headers.get("retry-after", 1)), 5.0))

    def total(self, *statuses: int) -> int:
        return sum(n for (_, s), n in self.statuses.items() if not statuses or s in statuses)


def test_eight_clients_for_minutes_get_no_errors_and_memory_stays_flat(server_process, b64):
    info = httpx.get(f"{server_process.url}/v1/info").json()
    start = time.monotonic()
    soak = Soak(server_process.url, requests_for(info, b64), start + SOAK_S)
    threads = [threading.Thread(target=soak.client, args=(i,), daemon=True) for i in range(CLIENTS)]
    for t in threads:
        t.start()
    time.sleep(WARMUP_S)
    rss_warm, answered_warm = server_process.rss_mib(), soak.total()
    for t in threads:
        t.join(SOAK_S + 120)
    rss_end = server_process.rss_mib()
    print(f"\nsoak: {soak.total()} answers in {time.monotonic() - start:.0f} s ({answered_warm} in the warm-up), "
          f"RSS {rss_warm:.0f} -> {rss_end:.0f} MiB; {sorted(soak.statuses.items())}")
    assert not any(t.is_alive() for t in threads)
    assert soak.total() == soak.total(200, 503), soak.statuses  # no 4xx (valid requests), no 5xx but a 503
    assert soak.bare_503 == 0
    assert soak.total(503) <= MAX_REFUSED_FRACTION * soak.total(), soak.statuses
    assert {p for (p, s) in soak.statuses if s == 200} == {"/v1/plan", "/v1/encode", "/v1/predict"}
    assert soak.total(200) > 10 * CLIENTS  # the server kept answering, not just survived
    assert rss_end - rss_warm < MAX_RSS_GROWTH_MIB, (rss_warm, rss_end)
