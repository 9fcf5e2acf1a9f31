"""The quick start of clients/python/README.md runs as written against a real server."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


def python_blocks(markdown: str, section: str) -> list[str]:
    body = markdown.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", body, flags=re.S)


def test_quick_start(server, frames: list[np.ndarray], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (code,) = python_blocks((ROOT / "clients/python/README.md").read_text(), "Quick start")
    Image.fromarray(frames[1]).save(tmp_path / "goal.png")  # the block's goal file
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(code.replace("http://127.0.0.1:8000", server.url), namespace)
    assert namespace["result"].actions.shape == (1, 2)
