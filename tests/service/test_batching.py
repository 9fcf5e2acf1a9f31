"""Concurrent /plan requests run in lockstep: fewer forward passes than requests, same answers as alone."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

pytestmark = pytest.mark.integration

CEM = {"samples": 32, "iterations": 3, "elites": 8, "horizon": 3}
SLOW_PLAN = {"samples": 2000, "iterations": 40, "elites": 10}  # ~1 s on the tiny model, one thread


@pytest.fixture
def batching(make_server):
    # A long max wait so that all eight requests, sent at once, meet in one batch even on a loaded CPU.
    return make_server(max_batch=8, max_wait_ms=1500)


@pytest.fixture
def unbatched(make_server):
    """The same checkpoint with batching off: every request runs alone, at once."""
    return make_server(max_batch=1, max_wait_ms=0)


def _concurrent(url: str, path: str, bodies: list[dict]) -> list[httpx.Response]:
    def send(body: dict) -> httpx.Response:
        with httpx.Client(base_url=url, timeout=60) as c:
            return c.post(path, json=body)

    with ThreadPoolExecutor(len(bodies)) as pool:
        return list(pool.map(send, bodies))


def test_eight_concurrent_plans_batch_and_match_unbatched(batching, unbatched, b64):
    bodies = [{"image": b64[i], "goal": b64[9 - i], "seed": 100 + i, "steps": 1 + i % 3, **CEM} for i in range(8)]
    bodies[3]["warm_start"] = [[5.0, -5.0]] * 3  # a warm start in one row must not disturb the others
    passes0, batches0 = batching.metric("cape_plan_forward_passes_total"), batching.metric("cape_batches_total")

    together = _concurrent(batching.url, "/v1/plan", bodies)

    assert all(r.status_code == 200 for r in together), [r.text for r in together]
    passes = batching.metric("cape_plan_forward_passes_total") - passes0
    batches = batching.metric("cape_batches_total", kind="plan") - batches0
    assert batches < 8 and passes < 8 * (CEM["iterations"] + 1)
    sizes_sum = batching.metric("cape_batch_size_sum", kind="plan")
    sizes_count = batching.metric("cape_batch_size_count", kind="plan")
    assert sizes_sum > sizes_count, "no batch held more than one request"
    assert max(r.json()["batch_size"] for r in together) > 1

    alone = [unbatched.client.post("/v1/plan", json=b) for b in bodies]
    assert [r.json()["batch_size"] for r in alone] == [1] * 8
    for t, a in zip(together, alone, strict=True):
        for key in ("actions", "plan", "cost", "costs"):
            assert t.json()[key] == a.json()[key], key  # bit-identical, not merely close


def test_different_configs_are_not_mixed(batching, b64):
    bodies = [{"image": b64[i], "goal": b64[5], "seed": i, **CEM, "samples": 16 + 16 * (i % 2)} for i in range(4)]
    results = _concurrent(batching.url, "/v1/plan", bodies)
    assert all(r.status_code == 200 for r in results)
    assert all(r.json()["batch_size"] <= 2 for r in results)  # two configs, two requests each


def test_concurrent_predicts_are_concatenated(make_server, unbatched, b64):
    # A slow plan occupies the worker first, so the burst of predicts is certainly queued together behind it
    # (sent bare, the four could trickle in one by one on a loaded CPU and each run alone).
    live = make_server(max_batch=8, max_wait_ms=1500, max_samples=2000, max_iterations=40)
    acts = [[[10.0, 0.0], [0.0, 10.0]], [[-10.0, 0.0], [0.0, 0.0]]]
    bodies = [{"image": b64[i], "actions": acts[: 1 + i % 2], "goal": b64[8]} for i in range(4)]
    before = live.metric("cape_batches_total", kind="predict")
    with ThreadPoolExecutor(1) as pool:
        slow = pool.submit(_concurrent, live.url, "/v1/plan", [{"image": b64[0], "goal": b64[1], **SLOW_PLAN}])
        time.sleep(0.3)
        together = _concurrent(live.url, "/v1/predict", bodies)
        assert slow.result()[0].status_code == 200
    assert all(r.status_code == 200 for r in together), [r.text for r in together]
    assert live.metric("cape_batches_total", kind="predict") - before < 4
    for body, r in zip(bodies, together, strict=True):
        alone = unbatched.client.post("/v1/predict", json=body).json()
        np.testing.assert_allclose(r.json()["predictions"], alone["predictions"], atol=1e-5)
        np.testing.assert_allclose(r.json()["costs"], alone["costs"], atol=1e-5)


def test_plans_in_different_cost_spaces_are_not_mixed(batching, unbatched, b64):
    bodies = [{"image": b64[i], "goal": b64[6], "seed": i, **CEM, "space": ("latent", "projected")[i % 2]}
              for i in range(4)]
    results = _concurrent(batching.url, "/v1/plan", bodies)
    assert all(r.status_code == 200 for r in results)
    assert all(r.json()["batch_size"] <= 2 for r in results)
    for body, r in zip(bodies, results, strict=True):
        assert r.json()["plan"] == unbatched.client.post("/v1/plan", json=body).json()["plan"]
