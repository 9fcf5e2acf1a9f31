"""Every endpoint's happy path against a live uvicorn server, with real PushT frames."""

from __future__ import annotations

import numpy as np
import pytest
from cape_client.wire import EncodeResponse, InfoResponse, PlanResponse, PredictResponse, RetrieveResponse

from tests.service.conftest import server_settings
from tests.support.live import LiveServer, tiny_checkpoint_at

pytestmark = pytest.mark.integration

PLAN = {"samples": 32, "iterations": 3, "elites": 8}


def test_health_ready_info(server, tiny_checkpoint):
    from cape.checkpoint import file_sha256

    assert server.client.get("/healthz").json() == {"status": "ok"}
    assert server.client.get("/readyz").json()["status"] == "ready"
    info = InfoResponse.model_validate(server.client.get("/v1/info").json())
    assert (info.encoder, info.image_size, info.action_dim, info.horizon) == ("conv", 16, 2, 4)
    assert info.action_names == ["dx", "dy"]
    assert info.checkpoint_sha256 == file_sha256(tiny_checkpoint)
    assert info.limits.max_samples == 256 and info.batching.max_batch == 8



def test_info_sub_objects_keep_their_wire_keys(server):
    """The typed defaults, limits and batching send the keys the untyped dicts sent, in the same order."""
    body = server.client.get("/v1/info").json()
    assert list(body["defaults"]) == ["horizon", "samples", "iterations", "elites"]
    assert list(body["limits"]) == ["max_body_bytes", "max_image_bytes", "max_image_pixels", "max_request_pixels",
                                    "max_samples", "max_iterations", "max_candidates", "max_images",
                                    "request_timeout_s", "max_header_bytes", "header_timeout_s", "body_timeout_s",
                                    "keep_alive_s", "max_connections"]
    assert body["batching"] == {"max_batch": 8, "max_wait_ms": 20.0, "queue_size": 16}


def test_plan_json(server, b64):
    r = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[3], "horizon": 3, "steps": 2,
                                             "seed": 7, **PLAN})
    assert r.status_code == 200, r.text
    body = PlanResponse.model_validate(r.json())
    assert np.shape(body.actions) == (2, 2) and np.shape(body.plan) == (3, 2)
    assert body.actions == body.plan[:2]
    assert len(body.costs) == 3 and np.isfinite(body.cost)
    assert {"decode", "queue", "encode", "plan", "total"} <= set(body.timing_ms)
    assert body.seed == 7 and body.horizon == 3
    assert r.headers["x-request-id"]


def test_plan_cost_spaces(server, b64):
    """`space` picks where the cosine is measured; the server's default (latent) is reported by /v1/info."""
    assert server.client.get("/v1/info").json()["default_space"] == "latent"
    req = {"image": b64[0], "goal": b64[3], "seed": 5, **PLAN}
    default, latent, projected = (server.client.post("/v1/plan", json={**req, **extra}).json()
                                  for extra in ({}, {"space": "latent"}, {"space": "projected"}))
    assert default["plan"] == latent["plan"] and default["cost"] == latent["cost"]
    assert projected["cost"] != latent["cost"]
    r = server.client.post("/v1/plan", json={**req, "space": "state"})  # the tiny model has no state head
    assert r.status_code == 422 and "no state head" in r.text, r.text
    r = server.client.post("/v1/plan", json={**req, "space": "dynamics"})
    assert r.status_code == 422 and "no state head" in r.text, r.text


def test_plan_in_the_dynamics_space(b64, tmp_path):
    """A model with a dynamics head plans with `space: dynamics`: the states its heads read, rolled out."""
    ckpt = tiny_checkpoint_at(tmp_path / "dyn.safetensors", state_features=("x", "y"), dynamics_frame="residual",
                              dynamics_state=("x", "y"))
    live = LiveServer(server_settings(ckpt)).start()
    try:
        req = {"image": b64[0], "goal": b64[3], "seed": 5, **PLAN}
        r = live.client.post("/v1/plan", json={**req, "space": "dynamics"})
        assert r.status_code == 200, r.text
        body = PlanResponse.model_validate(r.json())
        latent = live.client.post("/v1/plan", json={**req, "space": "latent"}).json()
        assert np.isfinite(body.cost) and body.cost != latent["cost"]
        # a request naming no space plans in the model's own, which /v1/info reports
        info = live.client.get("/v1/info").json()
        assert info["default_space"] == "dynamics"
        assert info["space_horizons"]["dynamics"] > info["space_horizons"]["latent"] == info["horizon"] == 4
        assert live.client.post("/v1/plan", json=req).json()["plan"] == body.plan
        # the dynamics head rolls out past the decoder's horizon (tiny: 4); the latent space does not
        long = {**req, "horizon": 8, "steps": 2}
        r = live.client.post("/v1/plan", json=long)
        assert r.status_code == 200 and len(r.json()["plan"]) == 8 and len(r.json()["actions"]) == 2, r.text
        r = live.client.post("/v1/plan", json={**long, "space": "latent"})
        assert r.status_code == 422 and "max horizon 4 in space='latent'" in r.text, r.text
    finally:
        live.stop()


def test_plan_same_seed_same_answer_and_drawn_seed_reproduces(server, b64):
    req = {"image": b64[0], "goal": b64[4], **PLAN}
    drawn = server.client.post("/v1/plan", json=req).json()
    again = server.client.post("/v1/plan", json={**req, "seed": drawn["seed"]}).json()
    assert again["plan"] == drawn["plan"] and again["costs"] == drawn["costs"]


@pytest.mark.parametrize("path", ["/v1/plan/form", "/v1/plan"])  # /v1/plan: multipart kept for old clients
def test_plan_multipart_equals_json(server, b64, pngs, path):
    fields = {"seed": "3", "horizon": "2", **{k: str(v) for k, v in PLAN.items()}}
    r = server.client.post(path, files={"image": ("a.png", pngs[0], "image/png"),
                                       "goal": ("b.png", pngs[2], "image/png")}, data=fields)
    assert r.status_code == 200, r.text
    js = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[2], "seed": 3, "horizon": 2, **PLAN})
    assert r.json()["plan"] == js.json()["plan"]


def test_plan_warm_start_bounds_and_data_url(server, b64):
    low, high = [-0.05, -0.05], [0.05, 0.05]
    r = server.client.post("/v1/plan", json={
        "image": "data:image/png;base64," + b64[0], "goal": b64[5], "horizon": 4, "seed": 1, "cost": "all",
        "warm_start": [[0.01, 0.0]] * 4, "bounds": {"low": low, "high": high}, **PLAN})
    assert r.status_code == 200, r.text
    plan = np.array(r.json()["plan"])
    assert (plan >= np.array(low) - 1e-6).all() and (plan <= np.array(high) + 1e-6).all()


def test_encode(server, b64):
    r = server.client.post("/v1/encode", json={"images": [b64[0], b64[1], b64[0]]})
    assert r.status_code == 200, r.text
    emb = np.array(EncodeResponse.model_validate(r.json()).embeddings)
    assert emb.shape == (3, 16)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(emb[0], emb[2], atol=1e-6)
    assert not np.allclose(emb[0], emb[1])


def test_predict_costs_match_encode(server, b64):
    actions = [[[10.0, 0.0], [10.0, 0.0]], [[0.0, -10.0], [0.0, -10.0]], [[-5.0, 5.0], [5.0, -5.0]]]
    r = server.client.post("/v1/predict", json={"image": b64[0], "actions": actions, "goal": b64[6]})
    assert r.status_code == 200, r.text
    body = PredictResponse.model_validate(r.json())
    pred = np.array(body.predictions)
    assert pred.shape == (3, 2, 16)
    goal = np.array(server.client.post("/v1/encode", json={"images": [b64[6]]}).json()["embeddings"][0])
    np.testing.assert_allclose(body.costs, 1 - pred[:, -1] @ goal, atol=1e-5)
    no_goal = server.client.post("/v1/predict", json={"image": b64[0], "actions": actions}).json()
    assert no_goal.get("costs") is None


def test_retrieve_ranks_by_score(server, b64):
    cands = [b64[i] for i in (1, 2, 3, 4, 5)]
    actions = [[25.0, 0.0], [25.0, 0.0]]
    r = server.client.post("/v1/retrieve", json={"image": b64[0], "actions": actions, "candidates": cands, "k": 3})
    assert r.status_code == 200, r.text
    results = RetrieveResponse.model_validate(r.json()).results
    assert len(results) == 3 and len({x.index for x in results}) == 3
    scores = [x.score for x in results]
    assert scores == sorted(scores, reverse=True)
    # The scores are cosine similarities of the prediction and each candidate's state token.
    pred = server.client.post("/v1/predict", json={"image": b64[0], "actions": [actions]}).json()["predictions"]
    keys = np.array(server.client.post("/v1/encode", json={"images": cands[:4]}).json()["embeddings"]
                    + server.client.post("/v1/encode", json={"images": cands[4:]}).json()["embeddings"])
    expected = keys @ np.array(pred[0][-1])
    np.testing.assert_allclose(scores, np.sort(expected)[::-1][:3], atol=1e-5)


def test_goal_cache_hits_on_repeated_goal(server, b64):
    before = server.metric("cape_goal_cache_total", result="hit")
    for seed in (1, 2):
        assert server.client.post("/v1/plan", json={"image": b64[seed], "goal": b64[9], "seed": seed,
                                                    **PLAN}).status_code == 200
    assert server.metric("cape_goal_cache_total", result="hit") >= before + 1


def test_request_id_echoed(server):
    r = server.client.get("/healthz", headers={"X-Request-ID": "robot-7.step-42"})
    assert r.headers["x-request-id"] == "robot-7.step-42"
    unsafe = server.client.get("/healthz", headers={"X-Request-ID": "a b\tc"})
    assert unsafe.headers["x-request-id"] != "a b\tc"  # never echo arbitrary header text into logs


def test_metrics_exposed(server, b64):
    server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "seed": 0, **PLAN})
    text = server.client.get("/metrics").text
    for name in ("cape_request_duration_seconds_bucket", "cape_batch_size_bucket", "cape_queue_depth",
                 "cape_plans_total", "cape_cem_iterations_total", "cape_plan_forward_passes_total"):
        assert name in text
    assert 'endpoint="/v1/plan"' in text
    assert server.metric("cape_cem_iterations_total") >= 2 * server.metric("cape_plans_total") > 0


def test_unexpected_error_is_plain_500_and_server_keeps_serving(server, b64, monkeypatch):
    def boom(jobs):
        raise RuntimeError("secret internal detail")

    monkeypatch.setattr(server.worker.engine, "encode_batch", boom)
    r = server.client.post("/v1/encode", json={"images": [b64[0]]})
    assert r.status_code == 500
    assert r.json()["error"]["code"] == "internal"
    assert "secret" not in r.text and "Traceback" not in r.text
    monkeypatch.undo()
    assert server.client.post("/v1/encode", json={"images": [b64[0]]}).status_code == 200


def test_bf16_server_casts_the_weights_and_serves(make_server, b64):
    live = make_server(dtype="bf16")
    assert live.client.get("/v1/info").json()["dtype"] == "bf16"
    r = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[3], "seed": 2, **PLAN})
    assert r.status_code == 200, r.text
    assert np.isfinite(r.json()["cost"]) and np.shape(r.json()["plan"]) == (4, 2)
    emb = np.array(live.client.post("/v1/encode", json={"images": [b64[0]]}).json()["embeddings"])
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-2)  # bf16 unit vectors


# --- a prefix: the rest of the chunk the robot is executing (issue 26) ------------------------------------

def test_a_plan_after_a_prefix_starts_after_it(server, b64, pngs):
    from cape_client import CapeClient

    base = {"image": b64[0], "goal": b64[1], "seed": 3, "horizon": 2, "samples": 16, "iterations": 2}
    plain = server.client.post("/v1/plan", json=base).json()
    after = server.client.post("/v1/plan", json={**base, "prefix": [[5.0, -5.0]]}).json()
    assert len(after["plan"]) == 2 and len(after["actions"]) == 2 and after["horizon"] == 2
    assert after["plan"] != plain["plan"]  # planned from where the prefix leaves the robot
    again = server.client.post("/v1/plan", json={**base, "prefix": [[5.0, -5.0]]}).json()
    assert again["plan"] == after["plan"]
    with CapeClient(server.url, retries=0) as client:  # the SDK sends the same request
        sdk = client.plan(pngs[0], pngs[1], seed=3, horizon=2, samples=16, iterations=2, prefix=[[5.0, -5.0]])
    assert sdk.plan.tolist() == after["plan"]
    form = server.client.post("/v1/plan/form", files={"image": pngs[0], "goal": pngs[1]},
                              data={"seed": "3", "horizon": "2", "samples": "16", "iterations": "2",
                                    "prefix": "[[5.0, -5.0]]"})
    assert form.status_code == 200 and form.json()["plan"] == after["plan"], form.text


@pytest.mark.parametrize(("prefix", "extra", "match"), [
    ([[0.0, 0.0]] * 3, {"horizon": 2}, "only 2 fit"),  # the tiny model predicts 4 steps at most
    ([[0.0, 0.0, 0.0]], {}, "shape"),
    ([], {}, "at least 1"),
    ([[1e9, 0.0]], {"bounds": {"low": [-10, -10], "high": [10, 10]}}, "outside the bounds"),
])
def test_bad_prefixes_get_a_422_naming_it(server, b64, prefix, extra, match):
    r = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "horizon": 3, "prefix": prefix,
                                             **extra})
    assert r.status_code == 422 and r.json()["error"]["field"].startswith("prefix"), r.text
    assert match in r.json()["error"]["message"], r.text
