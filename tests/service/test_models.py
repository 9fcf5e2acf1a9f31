"""One server, several models (CAPE_CHECKPOINTS): routing by the `model` field, the default, unknown names,
per-model batching, GET /v1/models, readiness of all, and metrics labelled by model.

The two tiny models differ in their action dims (2 and 4), so a request routed to the wrong one fails or
answers the wrong shape.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from cape_client.wire import ErrorBody, InfoResponse, ModelsResponse

from tests.service.conftest import models_settings
from tests.support.live import LiveServer, WorkerHold, tiny_arm_checkpoint_at, until

pytestmark = pytest.mark.integration

CEM = {"samples": 16, "iterations": 2, "elites": 4, "horizon": 3, "seed": 7}


@pytest.fixture(scope="module")
def arm_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_arm_checkpoint_at(tmp_path_factory.mktemp("arm") / "arm.safetensors")


@pytest.fixture(scope="module")
def two(tiny_checkpoint: Path, arm_checkpoint: Path):
    """A server of both models: "pusht" (2-D actions, the default) and "arm" (4-D)."""
    live = LiveServer(models_settings({"pusht": tiny_checkpoint, "arm": arm_checkpoint})).start()
    yield live
    live.stop()


@pytest.fixture
def make_models():
    """Start servers of several models (not waiting for readiness); all are stopped after the test."""
    started: list[LiveServer] = []

    def make(checkpoints: dict[str, Path], loader=None) -> LiveServer:
        started.append(LiveServer(models_settings(checkpoints), loader).start(wait_ready=False))
        return started[-1]

    yield make
    for live in started:
        live.stop()


@pytest.fixture(scope="module")
def arm_alone(arm_checkpoint: Path):
    """The arm model on a one-model server: what the two-model server must answer for model="arm"."""
    live = LiveServer(models_settings({"arm": arm_checkpoint})).start()
    yield live
    live.stop()


def _error(r: httpx.Response, status: int, code: str) -> str:
    assert r.status_code == status, r.text
    err = ErrorBody.model_validate(r.json()).error
    assert err.code == code, r.text
    return err.message


def test_models_lists_each_model_with_its_card(two, tiny_checkpoint, arm_checkpoint):
    models = ModelsResponse.model_validate(two.client.get("/v1/models").json())
    assert models.default == "pusht"
    assert [(m.name, m.default) for m in models.models] == [("pusht", True), ("arm", False)]
    pusht, arm = (m.info for m in models.models)
    assert (pusht.action_dim, pusht.action_names, pusht.name) == (2, ["dx", "dy"], "pusht")
    assert (arm.action_dim, arm.action_names, arm.name) == (4, ["dx", "dy", "dz", "gripper"], "arm")
    assert pusht.checkpoint_sha256 != arm.checkpoint_sha256 and len(arm.checkpoint_sha256) == 64
    assert arm.dtype == "fp32" and arm.limits is not None and len(arm.action_mean or []) == 4
    # Each entry is what /v1/info?model=NAME answers.
    for entry in models.models:
        info = InfoResponse.model_validate(two.client.get("/v1/info", params={"model": entry.name}).json())
        assert info == entry.info


def test_info_defaults_to_the_first_model(two):
    assert two.client.get("/v1/info").json() == two.client.get("/v1/info?model=pusht").json()
    assert two.client.get("/v1/info?model=arm").json()["action_dim"] == 4


def test_plans_route_by_model_and_match_a_one_model_server(two, arm_alone, b64):
    body = {"image": b64[0], "goal": b64[3], **CEM}
    arm = two.client.post("/v1/plan", json={**body, "model": "arm"})
    assert arm.status_code == 200, arm.text
    assert len(arm.json()["plan"][0]) == 4
    alone = arm_alone.client.post("/v1/plan", json=body).json()
    assert arm.json()["plan"] == alone["plan"] and arm.json()["cost"] == alone["cost"]  # bit for bit
    default = two.client.post("/v1/plan", json=body).json()
    assert len(default["plan"][0]) == 2
    assert two.client.post("/v1/plan", json={**body, "model": "pusht"}).json()["plan"] == default["plan"]


def test_plan_form_takes_the_model_part(two, pngs):
    files = {"image": ("a.png", pngs[0], "image/png"), "goal": ("g.png", pngs[2], "image/png")}
    r = two.client.post("/v1/plan/form", files=files, data={"model": "arm", "horizon": "2", "samples": "8",
                                                           "iterations": "1", "elites": "2"})
    assert r.status_code == 200, r.text
    assert len(r.json()["actions"][0]) == 4


def test_encode_predict_retrieve_route_by_model(two, b64):
    assert two.client.post("/v1/encode", json={"images": [b64[0]], "model": "arm"}).status_code == 200
    arm_actions = [[[1.0, 0.0, 0.5, 0.0]] * 3]
    ok = two.client.post("/v1/predict", json={"image": b64[0], "actions": arm_actions, "goal": b64[1],
                                              "model": "arm"})
    assert ok.status_code == 200 and len(ok.json()["costs"]) == 1, ok.text
    # 4-D actions are wrong for the default (2-D) model: the route did not silently pick the arm.
    _error(two.client.post("/v1/predict", json={"image": b64[0], "actions": arm_actions}), 422, "invalid_shape")
    r = two.client.post("/v1/retrieve", json={"image": b64[0], "actions": [[0.0, 1.0, 0.0, 1.0]] * 2,
                                              "candidates": b64[1:4], "k": 2, "model": "arm"})
    assert r.status_code == 200 and len(r.json()["results"]) == 2, r.text


@pytest.mark.parametrize(("method", "path", "body"), [
    ("POST", "/v1/plan", {"image": "x", "goal": "x", "model": "nope"}),
    ("POST", "/v1/encode", {"images": ["x"], "model": "nope"}),
    ("POST", "/v1/predict", {"image": "x", "actions": [[[0.0, 0.0]]], "model": "nope"}),
    ("POST", "/v1/retrieve", {"image": "x", "actions": [[0.0, 0.0]], "candidates": ["x"], "model": "nope"}),
    ("GET", "/v1/info?model=nope", None),
])
def test_an_unknown_model_is_404_naming_the_known_ones(two, method, path, body):
    r = two.client.request(method, path, json=body)
    message = _error(r, 404, "unknown_model")
    assert "'nope'" in message and "'pusht'" in message and "'arm'" in message
    assert r.json()["error"]["field"] == "model"
    assert two.worker._arriving == 0  # admitted before the body was read, then released


def test_a_malformed_model_name_is_422(two, b64):
    r = two.client.post("/v1/encode", json={"images": [b64[0]], "model": "no such/model"})
    assert _error(r, 422, "invalid_request").startswith("model:")


def test_models_never_share_a_batch(two, b64):
    """Plans of both models, queued together with one CEM config, run as one batch per model."""
    hold = WorkerHold(two)  # the default model's plan_batch: holds the worker on a first plan
    hold.hold()
    body = {"image": b64[0], "goal": b64[5], **CEM}
    before = {m: two.metric("cape_batches_total", kind="plan", model=m) for m in ("pusht", "arm")}

    def send(model: str) -> httpx.Response:
        with httpx.Client(base_url=two.url, timeout=60) as c:
            return c.post("/v1/plan", json={**body, "model": model})

    try:
        with ThreadPoolExecutor(7) as pool:
            first = pool.submit(send, "pusht")
            until(lambda: hold.started == 1, 30, "the first plan never started")
            rest = [pool.submit(send, m) for m in ("arm", "pusht", "arm", "pusht", "arm", "pusht")]
            until(lambda: len(two.worker._queue) == 6, 30, "the plans never queued")
            hold.release()
            answers = [f.result() for f in rest]
    finally:
        hold.release()
    assert first.result().status_code == 200
    for r, model in zip(answers, ("arm", "pusht") * 3, strict=True):
        assert r.status_code == 200, r.text
        assert (r.json()["batch_size"], len(r.json()["plan"][0])) == (3, 4 if model == "arm" else 2)
    assert two.metric("cape_batches_total", kind="plan", model="arm") - before["arm"] == 1
    assert two.metric("cape_batches_total", kind="plan", model="pusht") - before["pusht"] == 2


def test_metrics_are_labelled_by_model(two, b64):
    body = {"image": b64[0], "goal": b64[2], **CEM}
    plans = {m: two.metric("cape_plans_total", model=m) for m in ("pusht", "arm")}
    assert two.client.post("/v1/plan", json={**body, "model": "arm"}).status_code == 200
    assert two.metric("cape_plans_total", model="arm") == plans["arm"] + 1
    assert two.metric("cape_plans_total", model="pusht") == plans["pusht"]
    assert two.metric("cape_requests_total", endpoint="/v1/plan", model="arm", status="200") >= 1
    assert two.metric("cape_request_duration_seconds_count", endpoint="/v1/plan", model="arm") >= 1
    assert two.client.get("/v1/info").status_code == 200
    assert two.metric("cape_requests_total", endpoint="/v1/info", model="pusht") >= 1
    assert two.metric("cape_requests_total", endpoint="/readyz", model="") >= 1  # no model answers /readyz
    text = two.client.get("/metrics").text
    assert 'cape_plan_forward_passes_total{model="arm"}' in text and 'cape_cem_iterations_total{model="pusht"}' in text


def test_ready_only_once_every_model_is_loaded(make_models, tiny_checkpoint, arm_checkpoint):
    from cape.checkpoint import load_checkpoint

    second = threading.Event()

    def loader(settings):
        if settings.checkpoint == arm_checkpoint:
            assert second.wait(30)
        return load_checkpoint(settings.checkpoint)

    live = make_models({"pusht": tiny_checkpoint, "arm": arm_checkpoint}, loader)
    try:
        until(lambda: live.worker.engines.get("pusht") is not None, 30, "the first model never loaded")
        assert live.client.get("/readyz").status_code == 503
        assert _error(live.client.get("/v1/models"), 503, "not_ready")
    finally:
        second.set()
    until(lambda: live.client.get("/readyz").status_code == 200, 30, "never ready")


def test_a_failed_second_model_names_itself(make_models, tiny_checkpoint, tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    live = make_models({"pusht": tiny_checkpoint, "arm": bad})
    until(lambda: live.client.get("/readyz").json()["status"] == "failed", 30, "the load never failed")
    assert "loading the model 'arm' failed" in live.client.get("/readyz").json()["detail"]


def test_a_one_model_server_serves_it_as_default(server):
    models = ModelsResponse.model_validate(server.client.get("/v1/models").json())
    assert [(m.name, m.default) for m in models.models] == [("default", True)] and models.default == "default"
    assert server.client.get("/v1/info").json()["name"] == "default"
    assert server.client.get("/v1/info?model=default").json() == server.client.get("/v1/info").json()
