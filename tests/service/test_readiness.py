"""/readyz is 503 until the lifespan's load and warm-up finish; /v1 answers 503 meanwhile, /healthz 200."""

from __future__ import annotations

import threading
import time

import pytest

from cape.checkpoint import load_checkpoint

pytestmark = pytest.mark.integration


def _wait(check, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_readyz_503_until_loaded_and_warmed(make_server, tiny_checkpoint, b64):
    release = threading.Event()
    warmed = []

    def slow_loader(settings):
        release.wait(30)  # a slow checkpoint load, held open by the test
        model = load_checkpoint(settings.checkpoint)
        original = model.context

        def counting_context(images):  # records that warm-up runs the model before ready
            warmed.append(images.shape)
            return original(images)

        model.context = counting_context
        return model

    live = make_server(loader=slow_loader, wait_ready=False)
    r = live.client.get("/readyz")
    assert r.status_code == 503 and r.json()["status"] == "loading" and r.headers["retry-after"]
    assert live.client.get("/healthz").status_code == 200
    plan = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1]})
    assert plan.status_code == 503 and plan.json()["error"]["code"] == "not_ready"
    assert live.metric("cape_ready") == 0
    assert not warmed

    release.set()
    _wait(lambda: live.client.get("/readyz").status_code == 200)
    assert live.client.get("/readyz").json()["status"] == "ready"
    assert warmed, "ready before the warm-up ran the model"
    assert live.metric("cape_ready") == 1
    assert live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "samples": 16,
                                              "iterations": 2, "elites": 4}).status_code == 200


def test_failed_load_stays_unready_with_the_reason(make_server, b64):
    def broken_loader(settings):
        raise FileNotFoundError("no such checkpoint: /missing.safetensors")

    live = make_server(loader=broken_loader, wait_ready=False)
    _wait(lambda: live.client.get("/readyz").json()["status"] == "failed")
    r = live.client.get("/readyz")
    assert r.status_code == 503 and "no such checkpoint" in r.json()["detail"]
    assert live.client.post("/v1/encode", json={"images": [b64[0]]}).status_code == 503
