"""Whether a state is the robot's own: PushT's pusher is, its block is not; fit-dynamics refuses the first."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cape import CapeConfig, CapeModel
from cape.cli import main
from cape.data import open_dataset
from cape.data.robot_state import action_explained
from cape.errors import CapeInputError
from cape.train.dynamics import DynamicsFitConfig, fit_dynamics

pytest.importorskip("gym_pusht")


@pytest.fixture(scope="module")
def pusht_data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("views")
    out = {}
    for view in ("full", "agent"):
        out[view] = root / f"{view}.safetensors"
        assert main(["data", "pusht", "--episodes", "12", "--seed", "1", "--steps", "20", "--image-size", "16",
                     "--out", str(out[view]), "--workers", "1", "--state", view]) == 0
    return out


def test_the_pusher_moves_as_its_actions_say_and_the_block_does_not(pusht_data: dict[str, Path]) -> None:
    ds = open_dataset(pusht_data["full"])
    names = tuple(ds.meta.info["state_names"])
    explained = action_explained(ds.state, ds.actions, ds.episode_ends, names)
    r2 = dict(zip(names, explained.r2, strict=True))
    assert r2["agent_x"] > 0.95 and r2["agent_y"] > 0.95 and max(r2["block_x"], r2["block_angle"]) < 0.7, r2
    assert not explained.robot_only
    agent = open_dataset(pusht_data["agent"])
    assert action_explained(agent.state, agent.actions, agent.episode_ends, ("agent_x", "agent_y")).robot_only


def test_fit_dynamics_refuses_a_robot_only_state(pusht_data: dict[str, Path]) -> None:
    cfg = CapeConfig.preset("tiny").replace(state_features=("agent_x", "agent_y"))
    model, ds = CapeModel(cfg), open_dataset(pusht_data["agent"])
    with pytest.raises(CapeInputError, match=r"robot's own.*--allow-robot-state"):
        fit_dynamics(model, [ds], DynamicsFitConfig(steps=2, val_every=1))
    forced = DynamicsFitConfig(steps=2, val_every=1, frame="residual", allow_robot_state=True)
    fitted, _ = fit_dynamics(model, [ds], forced)
    assert fitted.config.dynamics_state == ("agent_x", "agent_y")


def test_train_notes_a_robot_only_state_head(pusht_data: dict[str, Path], tmp_path: Path, capsys) -> None:
    assert main(["train", "--preset", "tiny", "--data", str(pusht_data["agent"]), "--out", str(tmp_path / "r"),
                 "--steps", "1", "--n-group", "2", "--group-size", "4", "--state-weight", "1", "--no-pretrained",
                 "--val-every", "1", "--ckpt-every", "1"]) == 0
    assert "is the robot's own" in capsys.readouterr().err
    assert np.isfinite(open_dataset(pusht_data["agent"]).state).all()
