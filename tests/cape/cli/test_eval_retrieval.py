"""`cape eval retrieval --data FILE` says which episodes of which file it measured, and that the checkpoint's
own training file is not held out."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cape.cli import main
from tests.cape.train.conftest import dot_dataset

TRAIN = ["--preset", "tiny", "--steps", "1", "--n-group", "2", "--group-size", "4", "--warmup", "1",
         "--val-every", "100", "--ckpt-every", "100", "--no-pretrained", "--threads", "1"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(checkpoint, its training file, another file)."""
    root = tmp_path_factory.mktemp("retrieval")
    data = dot_dataset(root / "train.safetensors", episodes=6, length=8)
    other = dot_dataset(root / "other.safetensors", episodes=5, length=8, seed=1)
    assert main(["train", "--data", str(data), "--out", str(root / "run"), *TRAIN]) == 0
    return root / "run" / "model.safetensors", data, other


def retrieval(checkpoint: Path, data: Path, out: Path) -> dict:
    assert main(["eval", "retrieval", "--checkpoint", str(checkpoint), "--data", str(data), "--episodes", "4",
                 "--pool-episodes", "2", "--horizons", "1", "--threads", "1", "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_the_training_file_is_named_and_not_called_held_out(trained, tmp_path: Path, capsys) -> None:
    checkpoint, data, _ = trained
    capsys.readouterr()
    result = retrieval(checkpoint, data, tmp_path / "r.json")
    head = capsys.readouterr().out.splitlines()[0]
    assert "held-out" not in head
    assert "episodes 0-3 of train.safetensors (4 of its 6)" in head and "training file: not held out" in head
    assert result["source"] in head


def test_another_file_says_which_episodes_it_used(trained, tmp_path: Path, capsys) -> None:
    checkpoint, _, other = trained
    capsys.readouterr()
    retrieval(checkpoint, other, tmp_path / "r.json")
    head = capsys.readouterr().out.splitlines()[0]
    assert "episodes 0-3 of other.safetensors (4 of its 5)" in head and "training file" not in head
