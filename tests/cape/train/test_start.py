"""A run's starting point (resume > init > the preset) and the preset's fit to the data, each said out loud."""

from __future__ import annotations

from pathlib import Path

import pytest

from cape.config import CapeConfig
from cape.data.format import open_dataset
from cape.train.config import TrainConfig
from cape.train.run_folder import MODEL_FILE
from cape.train.start import StartingPoint, fit_config_to_data, resolve_start
from cape.train.trainer import Trainer

TINY = CapeConfig.preset("tiny")


def test_resume_beats_init_beats_the_preset(tmp_path: Path) -> None:
    init = tmp_path / "init.safetensors"
    assert resolve_start(tmp_path, resume=False, init=None) == StartingPoint(
        "scratch", None, "a new model from the preset")
    assert resolve_start(tmp_path, resume=False, init=init).source == "init"
    fresh = resolve_start(tmp_path, resume=True, init=init)  # nothing saved yet: --init still wins over scratch
    assert (fresh.source, fresh.path) == ("init", init) and "no checkpoint" in fresh.reason
    (tmp_path / MODEL_FILE).write_bytes(b"")
    again = resolve_start(tmp_path, resume=True, init=init)
    assert (again.source, again.path) == ("resume", tmp_path / MODEL_FILE)
    assert "not reloaded" in again.reason  # the ignored --init is named, not silently dropped
    assert resolve_start(tmp_path, resume=False, init=None).source == "scratch"  # a run there needs --resume


def test_the_presets_action_space_is_replaced_by_the_datas_with_a_note(dot_data: Path) -> None:
    ds = open_dataset(dot_data)
    other = TINY.replace(action_dim=3, action_names=("a", "b", "c"))
    cfg, notes = fit_config_to_data(other, ds, None)
    assert (cfg.action_dim, cfg.action_names) == (ds.action_dim, ds.meta.action_names)
    assert len(notes) == 1 and "['a', 'b', 'c']" in notes[0]
    same, none = fit_config_to_data(cfg, ds, None)
    assert same == cfg and none == []


def test_the_trainer_says_where_it_started(dot_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = TrainConfig(steps=1, n_group=2, group_size=4, warmup=1, val_every=100, ckpt_every=100)
    trainer = Trainer(TINY.replace(action_dim=3, action_names=("a", "b", "c")), dot_data, tmp_path, cfg,
                      pretrained=False)
    err = capsys.readouterr().err
    assert trainer.start.source == "scratch" and "start: a new model" in err and "config: preset tiny" in err
    assert trainer.model.config.action_dim == open_dataset(dot_data).action_dim
