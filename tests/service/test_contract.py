"""/v1/info carries the action contract (demo model; a model trained on LeRobot data) and recent plan times;
plans without `bounds` stay inside the recorded action range."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from cape_client import CapeClient

from cape import PUSHT_CHECKPOINT, CapeConfig
from tests.service.conftest import server_settings
from tests.support.live import LiveServer


@pytest.fixture
def live(request: pytest.FixtureRequest) -> Iterator[LiveServer]:
    server = LiveServer(server_settings(request.param)).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def lerobot_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("pyarrow")
    pytest.importorskip("av")
    from cape.data.lerobot import LeRobotImport, import_lerobot
    from cape.train.config import TrainConfig
    from cape.train.trainer import Trainer
    from tests.cape.data.test_lerobot import write_lerobot

    tmp = tmp_path_factory.mktemp("lerobot_model")
    write_lerobot(tmp / "ds")
    import_lerobot(LeRobotImport(root=tmp / "ds", image_size=32), tmp / "data.safetensors")
    cfg = TrainConfig(steps=1, n_group=2, group_size=2, warmup=1, log_every=1, val_every=10_000,
                      ckpt_every=10_000, seed=0)
    Trainer(CapeConfig.preset("tiny").replace(horizon=2), tmp / "data.safetensors", tmp / "run", cfg,
            pretrained=False).run(progress=False)
    return tmp / "run" / "model.safetensors"


def _plan(url: str, png: str, **extra: object) -> dict:
    body = {"image": png, "goal": png, "samples": 32, "iterations": 2, "seed": 0, **extra}
    r = httpx.post(f"{url}/v1/plan", json=body, timeout=60)
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.parametrize("live", [PUSHT_CHECKPOINT], indirect=True)
def test_demo_info_has_pushts_contract_and_recent_plan_times(live: LiveServer, b64: list[str]) -> None:
    info = httpx.get(f"{live.url}/v1/info").json()
    assert info["action_contract"] == {
        "names": ["dx", "dy"], "units": "px of the 512x512 PushT workspace (relative pusher target)",
        "relative": True, "hold_steps": 5, "fps": 2.0, "low": [-80.0, -80.0], "high": [80.0, 80.0],
        "frame_size": [96, 96], "env": "pusht"}  # the bundled model's data generator names it
    with CapeClient(live.url) as client:  # the SDK's typed view of the same card
        sdk = client.info().action_contract
    assert sdk is not None and (sdk.hold_steps, sdk.relative, sdk.high) == (5, True, [80.0, 80.0])
    assert info["recent_plan_ms"] == {}  # no plan yet (the warm-up is not a client's plan)
    for _ in range(3):
        _plan(live.url, b64[0])
    recent = httpx.get(f"{live.url}/v1/info").json()["recent_plan_ms"]
    assert recent["count"] == 3 and 0 < recent["p50"] <= recent["p95"]


def test_lerobot_model_info_and_default_bounds(lerobot_checkpoint: Path, b64: list[str]) -> None:
    from tests.cape.data.test_lerobot import STATS_HIGH, STATS_LOW

    live = LiveServer(server_settings(lerobot_checkpoint)).start()
    try:
        contract = httpx.get(f"{live.url}/v1/info").json()["action_contract"]
        assert contract["names"] == ["x", "y", "z"] and contract["relative"] is None
        assert (contract["low"], contract["high"]) == (STATS_LOW, STATS_HIGH)
        assert contract["hold_steps"] == 1 and contract["fps"] == 10.0
        far = [[100.0, 100.0, 100.0]] * 2  # a warm start far outside the data: unbounded, the plan stays there
        plan = np.asarray(_plan(live.url, b64[0], horizon=2, warm_start=far)["plan"])
        assert np.allclose(plan, np.broadcast_to(STATS_HIGH, plan.shape), atol=1e-4)
        wide = {"low": [-1e3] * 3, "high": [1e3] * 3}  # a request's own bounds still win
        assert np.asarray(_plan(live.url, b64[0], horizon=2, warm_start=far, bounds=wide)["plan"]).min() > 50
    finally:
        live.stop()
