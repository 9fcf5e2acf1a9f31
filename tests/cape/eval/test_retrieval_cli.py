"""`cape eval retrieval` end to end on a tiny random model, and the retrieval helpers it adds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

pytest.importorskip("gym_pusht")

from cape import load_checkpoint
from cape.cli import main
from cape.data.format import DatasetMeta, write_dataset
from cape.eval.retrieval import query_starts, top_matches

pytestmark = pytest.mark.integration


def test_generated_episodes_table_json_png(tiny_checkpoint: Path, tmp_path: Path, capsys) -> None:
    out, png = tmp_path / "r.json", tmp_path / "r.png"
    argv = ["eval", "retrieval", "--checkpoint", str(tiny_checkpoint), "--episodes", "2", "--steps", "7",
            "--pool-episodes", "2", "--json", str(out), "--png", str(png), "--threads", "1"]
    assert main(argv) == 0
    assert "zero-action Hit@1" in capsys.readouterr().out
    data = json.loads(out.read_text())
    for method in ("cape", "zero_action"):
        assert set(data[method]) == {"1", "3", "5"}
        for per_k in data[method].values():
            assert set(per_k) == {"hit@1", "hit@5", "hit@10"}
            assert all(0.0 <= v <= 100.0 for v in per_k.values())
    assert data["pool_sizes"] == [16] and data["queries"] == {"1": 14, "3": 10, "5": 6}
    assert Image.open(png).size[0] > 6 * 32


def test_native_dataset(tiny_checkpoint: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (12, 16, 16, 3), dtype=np.uint8)
    actions = rng.normal(0, 20, (12, 2)).astype(np.float32)
    path = write_dataset(tmp_path / "d.safetensors", frames, actions, np.array([6, 12]),
                         DatasetMeta(action_names=("dx", "dy")))
    out = tmp_path / "r.json"
    assert main(["eval", "retrieval", "--checkpoint", str(tiny_checkpoint), "--data", str(path),
                 "--json", str(out), "--horizons", "1", "5"]) == 0
    data = json.loads(out.read_text())
    assert set(data["cape"]) == {"1", "5"} and data["queries"] == {"1": 10, "5": 2}


def test_top_matches_never_return_the_query_frame(tiny_checkpoint: Path) -> None:
    model = load_checkpoint(tiny_checkpoint)
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (10, 16, 16, 3), dtype=np.uint8)
    actions = rng.normal(0, 20, (10, 2)).astype(np.float32)
    starts = query_starts([(0, 5), (5, 10)], 2)
    assert starts.tolist() == [0, 1, 2, 5, 6, 7]
    with torch.no_grad():
        top = top_matches(model, frames, actions, starts, 2, k=4)
    assert top.shape == (6, 4)
    assert not (top == starts[:, None]).any()


def test_horizons_beyond_the_model_are_rejected(tiny_checkpoint: Path) -> None:
    assert main(["eval", "retrieval", "--checkpoint", str(tiny_checkpoint), "--horizons", "9"]) == 2
