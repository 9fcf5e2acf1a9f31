"""Peak memory of the worst legal requests at the default settings, in a real server process.

The server runs in a child process (the demo checkpoint, default limits, one torch thread); its peak resident
size (VmHWM in /proc/<pid>/status) after each request must stay under PEAK_BOUND. The requests are the most
decoded pixels the defaults allow (max_request_pixels = 32 images of max_image_pixels): 32 solid 2048² PNGs in
one /v1/encode body (0.5 MB that decode to 400 MB of pixels), a /v1/retrieve with 31 such candidates, and a
/v1/retrieve with 1,024 candidates of 361². Before issue 12 the first peaked at 4.2 GiB
(docs/service.md, "Memory").

    PYTHONPATH=. python tests/service/test_memory.py   # the figures of docs/service.md, from the repository root
"""

from __future__ import annotations

import base64
import io
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

pytestmark = [pytest.mark.slow, pytest.mark.integration]

GiB = 1024**3
PEAK_BOUND = 1 * GiB  # documented in docs/service.md, "Memory"
ROOT = Path(__file__).resolve().parents[2]
# The child: a real uvicorn server on loopback with the default settings (settings from init arguments only).
_CHILD = """
import sys
from tests.support.live import IsolatedSettings, LiveServer
live = LiveServer(IsolatedSettings(threads=1, access_log=False, dtype=sys.argv[1])).start(timeout=300)
print(live.url, flush=True)
sys.stdin.read()
live.stop()
"""


def _png(side: int, width: int | None = None) -> str:
    """A solid grey PNG, base64: a few kB that decode to side x width x 3 bytes."""
    buf = io.BytesIO()
    Image.new("RGB", (width or side, side), (90, 120, 150)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def worst_requests() -> dict[str, tuple[str, dict]]:
    """name -> (path, body): each decodes 32 x 2048² pixels, the default max_request_pixels, or just under."""
    big, small = _png(2048), _png(361)
    actions = [[0.0, 0.0]] * 5
    return {
        "encode 32 x 2048²": ("/v1/encode", {"images": [big] * 32}),
        "retrieve 1 + 31 x 2048²": ("/v1/retrieve", {"image": big, "actions": actions, "candidates": [big] * 31,
                                                     "k": 5}),
        "retrieve 1 + 1024 x 361²": ("/v1/retrieve", {"image": small, "actions": actions,
                                                      "candidates": [small] * 1024, "k": 5}),
    }


def vm_hwm(pid: int) -> int:
    """Peak resident bytes of process `pid` so far."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmHWM in /proc/<pid>/status")


def settle(pid: int, timeout: float = 300) -> None:
    """Wait until process `pid` stops using CPU: a request that timed out (504) may still be running."""
    def cpu() -> int:
        return sum(int(v) for v in Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[11:13])

    end, last = time.monotonic() + timeout, -1
    while time.monotonic() < end and (now := cpu()) != last:
        last = now
        time.sleep(1.0)


@contextmanager
def server_process(dtype: str = "fp32") -> Iterator[tuple[subprocess.Popen, str]]:
    child = subprocess.Popen([sys.executable, "-c", _CHILD, dtype], cwd=Path.cwd(), stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        url = child.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), f"the server did not start (exit {child.poll()})"
        yield child, url
    finally:
        assert child.stdin is not None
        child.stdin.close()
        try:
            child.wait(60)
        except subprocess.TimeoutExpired:
            child.kill()


Peaks = dict[str, tuple[int, int, float]]


def measure(requests: dict[str, tuple[str, dict]]) -> tuple[int, Peaks, dict]:
    """(peak after start-up, {name: (status, peak after the request, seconds)}, the server's limits); each
    request in a fresh server."""
    start, out, limits = 0, {}, {}
    for name, (path, body) in requests.items():
        with server_process() as (child, url), httpx.Client(base_url=url, timeout=600) as client:
            start = max(start, vm_hwm(child.pid))
            limits = client.get("/v1/info").json()["limits"]
            t0 = time.perf_counter()
            status = client.post(path, json=body).status_code
            seconds = time.perf_counter() - t0
            settle(child.pid)
            out[name] = (status, vm_hwm(child.pid), seconds)
    return start, out, limits


def test_the_worst_legal_requests_stay_under_the_memory_bound(monkeypatch):
    monkeypatch.chdir(ROOT)
    _, peaks, limits = measure(worst_requests())
    # the requests are the worst legal ones only while the defaults are these
    assert limits["max_request_pixels"] == 32 * limits["max_image_pixels"] == 32 * 2048 * 2048
    assert limits["max_images"] >= 32 and limits["max_candidates"] >= 1024
    for name, (status, peak, _) in peaks.items():
        assert status == 200, name
        assert peak < PEAK_BOUND, f"{name}: peak RSS {peak / GiB:.2f} GiB"


# --- memory across request shapes (issue 28 H) ------------------------------------------------------------

MAX_GROWTH = 1.5  # RSS after the sweep over its RSS when ready; documented in docs/service.md, "Memory"
SIZES = [1, 2, 3, 5, 8, 13, 21, 34, 55, 89, 144, 233, 300, 377, 610, 987, 1597, 2000]  # up to max_samples


def vm_rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS in /proc/<pid>/status")


def shape_sweep(client: httpx.Client, model: str) -> None:
    """Every endpoint over the legal range of N (to max_samples) and H (to the model's horizon)."""
    info = client.get("/v1/info", params={"model": model}).json()
    a, horizon, img = info["action_dim"], info["horizon"], _png(96)
    assert info["limits"]["max_samples"] == SIZES[-1]
    bodies = [("/v1/predict", {"image": img, "goal": img, "actions": [[[0.1] * a] * h] * n})
              for n in SIZES for h in range(1, horizon + 1)]
    bodies += [("/v1/plan", {"image": img, "goal": img, "samples": n, "iterations": 1, "horizon": h, "seed": 0})
               for n in SIZES[1:] for h in range(1, horizon + 1)]
    bodies += [("/v1/encode", {"images": [img] * n}) for n in range(1, 9)]
    bodies += [("/v1/retrieve", {"image": img, "actions": [[0.1] * a] * horizon, "candidates": [img] * n, "k": 1})
               for n in (1, 2, 5, 16, 64, 200)]
    for path, body in bodies:
        r = client.post(path, json={"model": model, **body})
        assert r.status_code == 200, f"{path}: {r.text[:300]}"


def measure_sweep(dtype: str) -> tuple[int, int]:
    """(RSS when ready, RSS after the sweep over every served model) of a fresh server."""
    with server_process(dtype) as (child, url), httpx.Client(base_url=url, timeout=600) as client:
        ready = vm_rss(child.pid)
        for entry in client.get("/v1/models").json()["models"]:
            shape_sweep(client, entry["name"])
        settle(child.pid)
        return ready, vm_rss(child.pid)


@pytest.mark.parametrize("dtype", ["fp32", "auto"])
def test_memory_stays_flat_across_request_shapes(monkeypatch, dtype):
    monkeypatch.chdir(ROOT)
    ready, after = measure_sweep(dtype)
    assert after < MAX_GROWTH * ready, f"RSS {ready / 2**20:.0f} MiB ready, {after / 2**20:.0f} MiB after the sweep"


# --- the biggest legal bodies, four at once (issue 28 C) ------------------------------------------------

MAX_STALL_S = 1.0  # the longest a /healthz may wait while they are read, parsed and refused or answered


def _noise_png(side: int) -> str:
    """A PNG of random pixels: incompressible, so `side` 1180 makes ~4 MiB, max_image_bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(side).integers(0, 256, (side, side, 3), dtype=np.uint8)).save(
        buf, format="PNG", compress_level=0)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def big_bodies(limits: dict) -> list[tuple[str, bytes]]:
    """Bodies just under max_body_bytes: images at max_image_bytes, and the most numbers a predict may hold."""
    image = _noise_png(1150)
    n = max(1, int(limits["max_body_bytes"] * 0.95) // len(image))
    encode = json.dumps({"images": [image] * n}).encode()
    numbers = [[[0.123456789012345] * 2] * 5] * limits["max_samples"]
    predict = json.dumps({"image": image, "actions": numbers}).encode()
    return [("/v1/encode", encode), ("/v1/predict", predict)] * 2


def measure_big_bodies() -> tuple[int, int, float, list[int]]:
    """(peak RSS when ready, peak after, the longest /healthz wait, the answers' statuses): four big bodies
    at once, /healthz polled meanwhile."""
    with server_process() as (child, url), httpx.Client(base_url=url, timeout=600) as client:
        start, bodies = vm_hwm(child.pid), big_bodies(client.get("/v1/info").json()["limits"])
        statuses: list[int] = []
        stall = 0.0

        def post(path: str, body: bytes) -> None:
            r = httpx.post(url + path, content=body, headers={"Content-Type": "application/json"}, timeout=600)
            statuses.append(r.status_code)

        threads = [threading.Thread(target=post, args=b) for b in bodies]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            t0 = time.perf_counter()
            client.get("/healthz")
            stall = max(stall, time.perf_counter() - t0)
            time.sleep(0.05)
        settle(child.pid)
        return start, vm_hwm(child.pid), stall, sorted(statuses)


def test_four_of_the_biggest_legal_bodies_at_once_stall_nothing(monkeypatch):
    monkeypatch.chdir(ROOT)
    _, peak, stall, statuses = measure_big_bodies()
    assert statuses and all(s in (200, 413, 422) for s in statuses), statuses
    assert stall < MAX_STALL_S, f"/healthz waited {stall:.2f} s"
    assert peak < PEAK_BOUND, f"peak RSS {peak / GiB:.2f} GiB"


def main() -> None:
    start, peaks, _ = measure(worst_requests())
    print(f"peak RSS after start-up: {start / 2**20:.0f} MiB")
    for name, (status, peak, seconds) in peaks.items():
        print(f"{name}: HTTP {status}, peak RSS {peak / 2**20:.0f} MiB, {seconds:.1f} s")
    start, peak, stall, statuses = measure_big_bodies()
    print(f"four biggest legal bodies at once: HTTP {statuses}, peak RSS {start / 2**20:.0f} -> {peak / 2**20:.0f} "
          f"MiB, longest /healthz {1000 * stall:.0f} ms")
    for dtype in ("fp32", "auto"):
        ready, after = measure_sweep(dtype)
        print(f"shape sweep, dtype {dtype}: RSS {ready / 2**20:.0f} MiB ready, {after / 2**20:.0f} MiB after "
              f"({after / ready:.2f} x)")


if __name__ == "__main__":
    main()
