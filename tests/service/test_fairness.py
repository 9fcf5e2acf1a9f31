"""One client's heavy plans beside another's small one, on the bundled PushT model in a real server (issue 28 D).

Client "heavy" sends eight plans of samples 2000, iterations 100 in the latent space at once (about 12 s each on
two cores); client "light" sends one plan at the defaults a second later. Before cost-aware admission every
plan timed out (504 at 30 s), the small one included. Now the heavy client holds at most its share
(`client_share_s`): the rest of its plans are refused at once with 429 and Retry-After, and the small plan waits
only behind the batch already running.

    PYTHONPATH=. python tests/service/test_fairness.py   # the figures of docs/service.md, from the repository root
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[2]
HEAVY = {"samples": 2000, "iterations": 100, "space": "latent", "seed": 0}
Answer = tuple[str, int, float]  # client, status, seconds


def _frames() -> tuple[str, str]:
    from cape_sims.pusht import PushTSim

    from tests.support.pngs import encode_png, to_b64

    sim = PushTSim(image_size=96)
    sim.reset(np.random.default_rng(0))
    start = sim.render()
    sim.step(np.array([40.0, 0.0]))
    return to_b64(encode_png(start)), to_b64(encode_png(sim.render()))


def measure(threads: int = 2) -> tuple[list[Answer], dict[str, float]]:
    """The answers ((client, status, seconds) in the order they came) and the server's refusal counters."""
    from cape import BUNDLED_MODELS
    from tests.support.live import IsolatedSettings, LiveServer

    settings = IsolatedSettings(api_keys=["heavy", "light"], threads=threads, access_log=False, dtype="auto",
                                checkpoints={"pusht": BUNDLED_MODELS["pusht"]})  # the server's own dtype
    live = LiveServer(settings).start()
    image, goal = _frames()
    out: list[Answer] = []

    def plan(key: str, knobs: dict) -> None:
        t0 = time.monotonic()
        r = httpx.post(f"{live.url}/v1/plan", json={"image": image, "goal": goal, **knobs},
                       headers={"Authorization": f"Bearer {key}"}, timeout=120)
        out.append((key, r.status_code, time.monotonic() - t0))

    try:
        clients = [threading.Thread(target=plan, args=("heavy", HEAVY)) for _ in range(8)]
        clients.append(threading.Thread(target=plan, args=("light", {"seed": 0})))
        for i, c in enumerate(clients):
            c.start()
            time.sleep(1.0 if i == 7 else 0.05)
        for c in clients:
            c.join()
        counters = {name: live.metric(name) for name in ("cape_overloaded_total", "cape_request_timeouts_total")}
    finally:
        live.stop()
    return out, counters


def test_a_small_plan_beside_heavy_ones_is_answered_within_one_share():
    answers, counters = measure()
    (light,) = [a for a in answers if a[0] == "light"]
    heavy = [a for a in answers if a[0] == "heavy"]
    assert light[1] == 200 and light[2] < 20.0, answers  # the share (10 s) and the running batch, not 30 s
    assert counters["cape_request_timeouts_total"] == 0, answers
    refused = [a for a in heavy if a[1] == 429]
    assert len(refused) >= 6 and all(a[2] < 3.0 for a in refused), answers
    assert counters["cape_overloaded_total"] == len(refused), counters


def main() -> None:
    answers, counters = measure()
    for client, status, seconds in answers:
        print(f"{client}: HTTP {status} after {seconds:.1f} s")
    print(counters)


if __name__ == "__main__":
    main()
