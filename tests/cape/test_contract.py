"""The action contract: recorded from the data, stored in checkpoints, and the planner's default bounds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cape import (
    ARM_CHECKPOINT,
    BUNDLED_MODELS,
    PUSHT_CHECKPOINT,
    CapeConfig,
    CapeModel,
    load_checkpoint,
    save_checkpoint,
)
from cape.contract import ActionContract, dataset_contract
from cape.data import DatasetMeta, open_dataset, write_dataset
from cape.errors import CheckpointError
from cape.plan import CEMConfig, default_bounds, goal_tokens, plan
from cape.train.config import TrainConfig
from cape.train.trainer import Trainer

TINY = CapeConfig.preset("tiny")
CONTRACT = ActionContract("px", True, 5, 2.0, (-3.0, -1.0), (3.0, 1.0), (16, 16))


def _dataset(path: Path, **meta: object) -> Path:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-2, 5, (12, 2)).astype(np.float32)
    actions[5] = actions[11] = 1000.0  # the rows after each episode's last frame: padding, not actions
    frames = rng.integers(0, 255, (12, 16, 24, 3), dtype=np.uint8)
    return write_dataset(path, frames, actions, np.array([6, 12]),
                         DatasetMeta(("dx", "dy"), "px", fps=4.0, frame_stride=3, **meta))


@pytest.mark.parametrize("kwargs", [{"hold_steps": 0}, {"fps": float("nan")}, {"low": (4.0, 0.0)},
                                    {"high": (1.0,)}, {"low": (), "high": ()}, {"high": (float("inf"), 1.0)}])
def test_invalid_contracts_are_refused(kwargs: dict) -> None:
    fields = {**CONTRACT.to_dict(), **kwargs}
    with pytest.raises(ValueError):
        ActionContract(**fields)


def test_dataset_contract_falls_back_to_the_range_the_actions_cover(tmp_path: Path) -> None:
    ds = open_dataset(_dataset(tmp_path / "d.safetensors"))
    c = dataset_contract(ds)
    used = np.delete(ds.actions, [5, 11], axis=0)
    assert c.low == tuple(used.min(0).tolist()) and c.high == tuple(used.max(0).tolist())
    assert max(c.high) < 1000  # padding rows are not actions
    assert (c.units, c.relative, c.hold_steps, c.fps, c.frame_size) == ("px", None, 3, 4.0, (16, 24))


def test_dataset_contract_prefers_the_recorded_bounds(tmp_path: Path) -> None:
    path = _dataset(tmp_path / "d.safetensors", action_relative=False, action_low=(-9.0, 0.0),
                    action_high=(9.0, 512.0))
    c = dataset_contract(open_dataset(path))
    assert (c.low, c.high, c.relative) == ((-9.0, 0.0), (9.0, 512.0), False)


def test_bounds_of_the_wrong_length_are_refused_at_write(tmp_path: Path) -> None:
    with pytest.raises(Exception, match="action_low has 1 values"):
        _dataset(tmp_path / "d.safetensors", action_low=(0.0,), action_high=(1.0, 1.0))


def test_checkpoint_round_trip_and_old_checkpoints(tmp_path: Path) -> None:
    model = CapeModel(TINY)
    save_checkpoint(model, tmp_path / "old.safetensors")
    assert load_checkpoint(tmp_path / "old.safetensors").action_contract is None
    model.set_action_contract(CONTRACT)
    assert load_checkpoint(save_checkpoint(model, tmp_path / "new.safetensors")).action_contract == CONTRACT


def test_a_corrupt_stored_contract_is_a_checkpoint_error(tmp_path: Path) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    model = CapeModel(TINY)
    model.set_action_contract(CONTRACT)
    path = save_checkpoint(model, tmp_path / "m.safetensors")
    with safe_open(str(path), framework="pt") as f:
        header, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    header["action_contract"] = json.dumps({**CONTRACT.to_dict(), "low": [5.0, 5.0]})  # low > high
    save_file(tensors, str(path), metadata=header)
    with pytest.raises(CheckpointError, match="action contract is invalid"):
        load_checkpoint(path)


def test_the_bundled_pusht_checkpoint_carries_pushts_contract() -> None:
    c = load_checkpoint(PUSHT_CHECKPOINT).action_contract
    assert c is not None and (c.relative, c.hold_steps, c.low, c.high, c.frame_size) == (
        True, 5, (-80.0, -80.0), (80.0, 80.0), (96, 96))


def test_the_arm_checkpoint_carries_meta_worlds_contract_and_state_head() -> None:
    model = load_checkpoint(ARM_CHECKPOINT)
    c = model.action_contract
    assert c is not None and (c.relative, c.hold_steps, c.low, c.high, c.frame_size) == (
        True, 5, (-1.0,) * 4, (1.0,) * 4, (96, 96))
    assert model.config.action_names == ("dx", "dy", "dz", "gripper")
    assert model.config.state_features == ("hand_x", "hand_y", "hand_z", "gripper", "object_x", "object_y", "object_z")
    assert ARM_CHECKPOINT.stat().st_size < 20e6  # the bound on a bundled model


def test_the_pixel_only_checkpoint_learned_from_no_object_pose() -> None:
    """The bundled `pusht`: its state head and its training data know the pusher's xy alone (what lerobot/pusht
    records), its keypoints and their dynamics were fitted on the frames, it plans with CEM over the points by
    default (its inverse head on request), and it fits the bound on a bundled model."""
    from cape.plan.cem import model_default_space
    from cape.plan.inverse import model_default_planner, model_planners

    model = load_checkpoint(PUSHT_CHECKPOINT)
    meta = model.checkpoint_info.metadata
    info = meta["data_info"]
    assert model.config.state_features == ("agent_x", "agent_y") and not model.config.dynamics_frame
    assert info["state_view"] == "agent" and info["state_names"] == ["agent_x", "agent_y"]
    assert model.config.keypoints == 8 and model.config.keypoint_dynamics_hidden > 0
    for fit in ("keypoint_fit", "keypoint_dynamics_fit", "inverse_fit"):  # each on the same agent-state data
        assert meta[fit]["data"] == ["data/pusht_agent.safetensors"], (fit, meta[fit]["data"])
    assert model_default_space(model.config) == "keypoints" and model_default_planner(model.config) == "cem"
    assert model_planners(model.config) == ("cem", "inverse")
    c = model.action_contract
    assert c is not None and (c.relative, c.hold_steps, c.low, c.high) == (True, 5, (-80.0, -80.0), (80.0, 80.0))
    assert PUSHT_CHECKPOINT.stat().st_size < 20e6


def test_the_planner_stays_within_the_recorded_bounds_by_default() -> None:
    torch.manual_seed(0)
    model = CapeModel(TINY).eval()
    model.set_action_stats(torch.zeros(2), torch.full((2,), 50.0))  # a wide prior: unbounded plans go far
    frames = torch.randint(0, 255, (1, 32, 32, 3), dtype=torch.uint8)
    cfg = CEMConfig(horizon=3, samples=32, elites=4, iterations=2, space="latent")
    goal = goal_tokens(model, model.context(frames.flip(1)), cfg.space)
    free, _ = plan(model, model.context(frames), goal, cfg, seeds=[0])
    assert default_bounds(model) is None and free.abs().max() > 3
    model.set_action_contract(CONTRACT)
    bounded, _ = plan(model, model.context(frames), goal, cfg, seeds=[0])
    assert (bounded[..., 0].abs() <= 3).all() and (bounded[..., 1].abs() <= 1).all()


def test_training_records_the_datas_contract(tmp_path: Path) -> None:
    cfg = TrainConfig(steps=1, n_group=2, group_size=2, warmup=1, log_every=1, val_every=10_000,
                      ckpt_every=10_000, seed=0)
    data = _dataset(tmp_path / "d.safetensors", action_relative=True, action_low=(-5.0, -5.0),
                    action_high=(5.0, 5.0))
    Trainer(TINY.replace(horizon=2), data, tmp_path / "run", cfg, pretrained=False).run(progress=False)
    c = load_checkpoint(tmp_path / "run" / "model.safetensors").action_contract
    assert c == ActionContract("px", True, 3, 4.0, (-5.0, -5.0), (5.0, 5.0), (16, 24))


def test_the_block_pose_reference_learned_from_the_simulators_block_pose() -> None:
    """checkpoints/pusht_block_pose.safetensors, the bundled `pusht` before the pixel-only model: kept in the
    repository as the reference that README.md and docs/evaluation.md compare against, in the `dynamics` space."""
    from cape.plan.cem import model_default_space
    from tests.support import BLOCK_POSE_CHECKPOINT

    model = load_checkpoint(BLOCK_POSE_CHECKPOINT)
    assert {"block_x", "block_y"} <= set(model.config.state_features) and model.config.dynamics_frame
    assert model_default_space(model.config) == "dynamics" and model.config.keypoints == 0
    assert BLOCK_POSE_CHECKPOINT.resolve() not in {p.resolve() for p in BUNDLED_MODELS.values()}
