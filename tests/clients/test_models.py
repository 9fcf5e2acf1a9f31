"""`CapeClient(url, model=...)` / `AsyncCapeClient(..., model=...)` against a real server of two models: every
call goes to the named model; `models()` lists them."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from cape_client import AsyncCapeClient, CapeAPIError, CapeClient, CapeRequestError, ModelEntry

from tests.support.live import IsolatedSettings, LiveServer, tiny_arm_checkpoint_at

pytestmark = pytest.mark.integration
CEM = {"horizon": 3, "samples": 16, "iterations": 2, "elites": 4, "seed": 3}


@pytest.fixture(scope="module")
def two(tiny_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory):
    arm = tiny_arm_checkpoint_at(tmp_path_factory.mktemp("arm") / "arm.safetensors")
    settings = IsolatedSettings(checkpoints={"pusht": tiny_checkpoint, "arm": arm}, threads=1, max_wait_ms=5,
                                default_samples=16, default_iterations=2, default_elites=4, access_log=False)
    live = LiveServer(settings).start()
    yield live
    live.stop()


def test_models_lists_them_with_the_default_first(two) -> None:
    with CapeClient(two.url, retries=0) as client:
        models = client.models()
    assert all(isinstance(m, ModelEntry) for m in models)
    assert [(m.name, m.default, m.info.action_dim) for m in models] == [("pusht", True, 2), ("arm", False, 4)]


def test_model_goes_with_every_call(two, frames) -> None:
    with CapeClient(two.url, model="arm", retries=0) as arm, CapeClient(two.url, retries=0) as default:
        assert (arm.info().action_dim, arm.info().name, default.info().name) == (4, "arm", "pusht")
        assert arm.plan(frames[0], frames[2], **CEM).plan.shape == (3, 4)
        assert default.plan(frames[0], frames[2], **CEM).plan.shape == (3, 2)
        p = arm.predict(frames[0], np.zeros((2, 3, 4)), goal=frames[1])
        assert p.costs is not None and p.costs.shape == (2,)
        assert arm.retrieve(frames[0], np.zeros((2, 4)), frames[1:4], k=2).indices.shape == (2,)
        assert arm.encode(frames[:2]).shape[0] == 2
        with pytest.raises(CapeAPIError) as err:  # 4-D actions are wrong for the default model
            default.predict(frames[0], np.zeros((2, 3, 4)))
        assert err.value.status == 422
    assert "model='arm'" in repr(arm)


def test_async_client_sends_the_model(two, frames) -> None:
    async def go() -> tuple[int, tuple[int, ...], list[str]]:
        async with AsyncCapeClient(two.url, model="arm", retries=0) as client:
            info, result, models = await asyncio.gather(client.info(), client.plan(frames[0], frames[1], **CEM),
                                                        client.models())
            return info.action_dim, result.plan.shape, [m.name for m in models]

    assert asyncio.run(go()) == (4, (3, 4), ["pusht", "arm"])


def test_an_unknown_model_is_the_servers_404(two, frames) -> None:
    with CapeClient(two.url, model="gripper", retries=0) as client:
        with pytest.raises(CapeAPIError) as err:
            client.plan(frames[0], frames[1], **CEM)
        assert (err.value.status, err.value.code, err.value.field) == (404, "unknown_model", "model")
        assert "'arm'" in err.value.message
        with pytest.raises(CapeAPIError, match="unknown_model"):
            client.info()


def test_a_malformed_name_fails_before_any_request() -> None:
    with pytest.raises(CapeRequestError) as err:
        CapeClient("http://127.0.0.1:9", model="no such/model")
    assert err.value.field == "model"
