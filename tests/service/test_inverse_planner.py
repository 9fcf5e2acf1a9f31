"""/v1/plan with the inverse planner on a real server: a model with an inverse dynamics head proposes by
default, answers the wire's shapes within the bounds, matches `plan_inverse` in process, and a model without
the head refuses the planner with a fix."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from cape_client.wire import ErrorBody, InfoResponse, PlanResponse

from cape import load_checkpoint
from cape.bounds import Bounds
from cape.plan.inverse import plan_inverse
from tests.service.conftest import models_settings
from tests.support.live import LiveServer, tiny_checkpoint_at

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def inverse_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint_at(tmp_path_factory.mktemp("inv") / "inv.safetensors", inverse_hidden=16)


@pytest.fixture(scope="module")
def keypoint_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint_at(tmp_path_factory.mktemp("kp") / "kp.safetensors", inverse_hidden=16, keypoints=3,
                              keypoint_width=8)


@pytest.fixture(scope="module")
def both(inverse_checkpoint: Path, keypoint_checkpoint: Path, tiny_checkpoint: Path):
    live = LiveServer(models_settings({"inv": inverse_checkpoint, "kp": keypoint_checkpoint,
                                       "plain": tiny_checkpoint})).start()
    yield live
    live.stop()


def test_info_names_the_planners(both) -> None:
    inv = InfoResponse.model_validate(both.client.get("/v1/info", params={"model": "inv"}).json())
    plain = InfoResponse.model_validate(both.client.get("/v1/info", params={"model": "plain"}).json())
    assert inv.default_planner == "inverse" and inv.planners == ["cem", "inverse"]
    assert plain.default_planner == "cem" and plain.planners == ["cem"]


def test_the_default_planner_proposes_as_in_process(both, b64, inverse_checkpoint: Path,
                                                    pusht_frames: list[np.ndarray]) -> None:
    body = {"image": b64[0], "goal": b64[4], "horizon": 3, "steps": 2, "model": "inv",
            "bounds": {"low": [-0.5, -0.5], "high": [0.5, 0.5]}}
    r = both.client.post("/v1/plan", json=body)
    assert r.status_code == 200, r.text
    out = PlanResponse.model_validate(r.json())
    assert np.array(out.actions).shape == (2, 2) and np.array(out.plan).shape == (3, 2)
    assert np.abs(np.array(out.plan)).max() <= 0.5
    model = load_checkpoint(inverse_checkpoint)
    with torch.no_grad():
        ctx = model.context(torch.from_numpy(pusht_frames[0][None]))
        goal = model.context(torch.from_numpy(pusht_frames[4][None]))
        expected, _ = plan_inverse(model, ctx, goal, 3, bounds=Bounds([-0.5, -0.5], [0.5, 0.5]))
    assert np.allclose(out.plan, expected[0].numpy(), atol=1e-5)
    again = both.client.post("/v1/plan", json={**body, "planner": "inverse", "samples": 5}).json()
    assert again["plan"] == r.json()["plan"]  # named or not, no search: the CEM knobs change nothing


def test_a_keypoint_model_reads_the_points_of_the_posted_images(both, b64, keypoint_checkpoint: Path,
                                                                pusht_frames: list[np.ndarray]) -> None:
    """The head of a model with a keypoint net reads the state token and the points of each image: the server's
    plan is the in-process one, and another goal image changes it."""
    body = {"image": b64[0], "goal": b64[4], "horizon": 3, "steps": 2, "model": "kp"}
    r = both.client.post("/v1/plan", json=body)
    assert r.status_code == 200, r.text
    model = load_checkpoint(keypoint_checkpoint)
    with torch.no_grad():
        ctx, goal = (model.context(torch.from_numpy(pusht_frames[i][None])) for i in (0, 4))
        assert ctx.keypoints is not None and ctx.keypoints.shape == (1, 3, 2)
        expected, _ = plan_inverse(model, ctx, goal, 3)
    assert np.allclose(r.json()["plan"], expected[0].numpy(), atol=1e-5)
    other = both.client.post("/v1/plan", json={**body, "goal": b64[1]}).json()
    assert other["plan"] != r.json()["plan"]


def test_a_model_without_the_head_refuses_it_with_a_fix(both, b64) -> None:
    r = both.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "model": "plain", "planner": "inverse"})
    assert r.status_code == 422, r.text
    err = ErrorBody.model_validate(r.json()).error
    assert err.field == "planner" and "cape fit-inverse" in err.message


def test_the_inverse_planner_takes_no_prefix(both, b64) -> None:
    r = both.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "model": "inv", "horizon": 2,
                                           "prefix": [[0.0, 0.0]]})
    assert r.status_code == 422 and ErrorBody.model_validate(r.json()).error.field == "prefix", r.text


def test_cem_still_plans_for_a_model_with_the_head(both, b64) -> None:
    r = both.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "model": "inv", "planner": "cem",
                                           "samples": 16, "iterations": 2, "elites": 4, "horizon": 2, "seed": 1})
    assert r.status_code == 200 and len(PlanResponse.model_validate(r.json()).costs) == 2, r.text
