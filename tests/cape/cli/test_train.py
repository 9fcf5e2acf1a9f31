"""`cape train` conventions: one run per --out folder, a folder as --data, --init on data of another action
scale, and a progress log that stays line by line when stderr is not a terminal."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cape import load_checkpoint, save_checkpoint
from cape.cli import main
from cape.data import open_dataset
from cape.data.split import action_stats, split_episodes
from cape.train.config import TrainConfig
from tests.cape.train.conftest import dot_dataset

FAST = ["--preset", "tiny", "--steps", "2", "--n-group", "2", "--group-size", "4", "--warmup", "1",
        "--val-every", "100", "--ckpt-every", "100", "--no-pretrained", "--threads", "1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return dot_dataset(tmp_path_factory.mktemp("dot") / "dot.safetensors", episodes=8, length=8)


def train(data: Path, out: Path, *extra: str) -> int:
    return main(["train", "--data", str(data), "--out", str(out), *FAST, *extra])


def log_steps(out: Path) -> list[int]:
    return [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]


def test_an_existing_run_is_refused_unless_resumed_or_overwritten(data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert train(data, out) == 0
    model_bytes = (out / "model.safetensors").read_bytes()
    capsys.readouterr()
    assert train(data, out) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"--out {out} already holds a run" in err
    assert "--resume" in err and "--overwrite" in err
    assert (out / "model.safetensors").read_bytes() == model_bytes and log_steps(out) == [2]  # untouched

    assert train(data, out, "--steps", "4", "--resume") == 0  # continues: the log goes on from step 2
    assert log_steps(out) == [2, 4]
    assert train(data, out, "--overwrite") == 0  # starts afresh: a new log, not appended to the old one
    assert log_steps(out) == [2]
    assert load_checkpoint(out / "model.safetensors").checkpoint_info.metadata["step"] == 2


def test_overwrite_keeps_the_old_run_when_the_new_one_cannot_start(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert train(data, out) == 0
    assert train(data, out, "--overwrite", "--init", str(tmp_path / "missing.safetensors")) == 2
    assert (out / "model.safetensors").is_file() and log_steps(out) == [2]


def test_resume_and_overwrite_exclude_each_other(data: Path, tmp_path: Path) -> None:
    with pytest.raises(SystemExit) as info:
        train(data, tmp_path / "run", "--resume", "--overwrite")
    assert info.value.code == 2


def test_a_folder_as_data_is_named_a_folder(tmp_path: Path, capsys) -> None:
    plain = tmp_path / "frames"
    plain.mkdir()
    assert main(["train", "--data", str(plain), "--out", str(tmp_path / "a"), *FAST]) == 2
    err = capsys.readouterr().err
    assert f"--data {plain} is a folder" in err and "does not exist" not in err
    lerobot = tmp_path / "pusht_lerobot"
    (lerobot / "meta").mkdir(parents=True)
    (lerobot / "meta" / "info.json").write_text("{}")
    assert main(["train", "--data", str(lerobot), "--out", str(tmp_path / "b"), *FAST]) == 2
    err = capsys.readouterr().err
    assert "LeRobot dataset" in err and f"`cape data lerobot {lerobot} --out FILE.safetensors`" in err
    assert "cape data pusht" not in err


def far_off_checkpoint(data: Path, tmp_path: Path) -> tuple[Path, np.ndarray]:
    """A checkpoint trained on `data` whose action std is set 5x the data's; returns it and the data's std."""
    assert train(data, tmp_path / "base") == 0
    model = load_checkpoint(tmp_path / "base" / "model.safetensors")
    ds = open_dataset(data)
    defaults = TrainConfig()  # the split `cape train` draws with its default --seed
    mean, std = action_stats(ds, split_episodes(ds.num_episodes, defaults.val_fraction, seed=defaults.seed).train)
    model.set_action_stats(torch.from_numpy(mean), torch.from_numpy(5 * std))
    init = tmp_path / "init.safetensors"
    save_checkpoint(model, init)
    return init, std


def test_init_warns_when_the_action_statistics_are_far_off(data: Path, tmp_path: Path, capsys) -> None:
    init, std = far_off_checkpoint(data, tmp_path)
    capsys.readouterr()
    assert train(data, tmp_path / "kept", "--init", str(init)) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "--renormalize-actions" in warnings[0] and "5.0x apart" in warnings[0]
    assert f"{5 * std[0]:.3g}" in warnings[0] and f"{std[0]:.3g}" in warnings[0]  # both figures
    kept = load_checkpoint(tmp_path / "kept" / "model.safetensors")
    torch.testing.assert_close(kept.action_std, torch.from_numpy(5 * std))

    assert train(data, tmp_path / "renorm", "--init", str(init), "--renormalize-actions") == 0
    assert "warning:" not in capsys.readouterr().err
    renorm = load_checkpoint(tmp_path / "renorm" / "model.safetensors")
    torch.testing.assert_close(renorm.action_std, torch.from_numpy(std))


def test_matching_statistics_do_not_warn_and_renormalize_needs_init(data: Path, tmp_path: Path, capsys) -> None:
    assert train(data, tmp_path / "base") == 0
    capsys.readouterr()
    assert train(data, tmp_path / "tuned", "--init", str(tmp_path / "base" / "model.safetensors")) == 0
    assert "warning:" not in capsys.readouterr().err
    assert train(data, tmp_path / "x", "--renormalize-actions") == 2
    assert "--renormalize-actions applies to --init" in capsys.readouterr().err


def test_progress_to_a_file_is_plain_lines(data: Path, tmp_path: Path, capsys) -> None:
    """capsys's stderr is not a terminal, as a log redirected to a file is not."""
    assert train(data, tmp_path / "run") == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    assert any(line.startswith("train: 2/2 (100 %), ") and "loss=" in line for line in err.splitlines())
