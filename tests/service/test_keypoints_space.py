"""The `keypoints` cost space in the service: a model with a keypoint net and its dynamics head plans there by
default, on a real server and in a batch of several robots, whose contexts keep each image's points."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from cape_client.wire import InfoResponse, PlanRequest

from cape import load_checkpoint
from cape.model import Context
from service.engine import Engine
from service.jobs import PlanJob
from service.metrics import Metrics
from tests.service.conftest import server_settings
from tests.support.live import LiveServer, tiny_checkpoint_at


@pytest.fixture(scope="module")
def keypoint_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint_at(tmp_path_factory.mktemp("kpdyn") / "kpdyn.safetensors", keypoints=3, keypoint_width=8,
                              keypoint_dynamics_hidden=16)


def test_a_batch_of_robots_plans_as_each_alone(keypoint_checkpoint: Path, b64: list[str]) -> None:
    """Three jobs in one lockstep CEM batch: each answer is the one it gets alone (the batch's context keeps every
    image's keypoints, which the space rolls out)."""
    model = load_checkpoint(keypoint_checkpoint)
    engine = Engine(model, goal_cache_size=4, metrics=Metrics())
    settings = server_settings(keypoint_checkpoint)
    jobs = [PlanJob.build(PlanRequest(image=b64[i], goal=b64[i + 3], seed=i), model.config, settings)
            for i in range(3)]
    assert jobs[0].cfg.space == "keypoints"
    with torch.inference_mode():  # as the worker runs it
        together = engine.run(jobs)
        alone_each = [engine.run([job])[0] for job in jobs]
    for answer, alone in zip(together, alone_each, strict=True):
        assert answer.batch_size == 3 and alone.batch_size == 1
        np.testing.assert_allclose(answer.plan, alone.plan, atol=1e-5)


def test_contexts_concatenate_with_their_keypoints(keypoint_checkpoint: Path, pusht_frames: list[np.ndarray]) -> None:
    model = load_checkpoint(keypoint_checkpoint)
    with torch.no_grad():
        parts = [model.context(torch.from_numpy(f[None])) for f in pusht_frames[:3]]
        whole = Context.concat(parts)
    assert torch.equal(whole.keypoints, torch.cat([p.keypoints for p in parts]))
    assert torch.equal(whole.kv[0][0], torch.cat([p.kv[0][0] for p in parts]))
    assert Context.concat([parts[0], parts[1].uncached()]).kv is None  # K/V only where every part has them


@pytest.mark.integration
def test_a_real_server_plans_in_the_keypoints_space_by_default(keypoint_checkpoint: Path, b64: list[str]) -> None:
    live = LiveServer(server_settings(keypoint_checkpoint)).start()
    try:
        info = InfoResponse.model_validate(live.client.get("/v1/info").json())
        assert info.default_space == "keypoints" and info.default_planner == "cem"
        assert info.space_horizons is not None and info.space_horizons["keypoints"] > info.horizon  # rolls out past H
        r = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[4], "horizon": 3})
        assert r.status_code == 200, r.text
        assert np.isfinite(r.json()["plan"]).all() and len(r.json()["plan"]) == 3
    finally:
        live.stop()


def test_a_bf16_engine_plans_in_the_keypoints_space_with_its_mlp_in_bf16(keypoint_checkpoint: Path,
                                                                         b64: list[str]) -> None:
    """CAPE_DTYPE=bf16 (`service.loading` casts the model): the points' dynamics MLP runs in bf16 on the fp32 points."""
    model = load_checkpoint(keypoint_checkpoint).cast(torch.bfloat16)
    assert model.keypoint_dynamics.net[0].weight.dtype == torch.bfloat16
    assert model.keypoint_dynamics.in_mean.dtype == torch.float32
    engine = Engine(model, goal_cache_size=4, metrics=Metrics())
    job = PlanJob.build(PlanRequest(image=b64[0], goal=b64[3], seed=0), model.config,
                        server_settings(keypoint_checkpoint))
    with torch.inference_mode():
        answer, = engine.run([job])
    assert job.cfg.space == "keypoints" and np.isfinite(answer.plan).all() and np.shape(answer.plan)[1] == 2
