"""`cape data lerobot` reports its progress, one plain line per interval when stderr is not a terminal."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("av")

from cape.cli import main
from tests.cape.data.test_lerobot import LENGTHS, write_lerobot


def test_lerobot_import_reports_progress(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    root = tmp_path / "ds"
    write_lerobot(root)
    monkeypatch.setattr("cape.progress.LINE_INTERVAL_S", 0.0)  # a line per episode, as a long import gets
    assert main(["data", "lerobot", str(root), "--out", str(tmp_path / "x.safetensors"), "--image-size", "16"]) == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [line for line in err.splitlines() if line.startswith("lerobot episodes: ")]
    n = len(LENGTHS)
    assert [line.split(",")[0] for line in lines] == [f"lerobot episodes: {i}/{n} ({100 * i / n:.0f} %)"
                                                      for i in (1, 2, 3, 3)]  # each episode, then the close
