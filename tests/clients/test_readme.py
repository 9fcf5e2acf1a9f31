"""The quick start of clients/python/README.md runs as written against a real server."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


def python_blocks(markdown: str, section: str) -> list[str]:
    body = markdown.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", body, flags=re.S)


def test_quick_start(server, monkeypatch: pytest.MonkeyPatch) -> None:
    (code,) = python_blocks((ROOT / "clients/python/README.md").read_text(), "Quick start")
    monkeypatch.chdir(ROOT)  # the block names the shipped goal file by its path from the repository root
    namespace: dict = {}
    exec(code.replace("http://127.0.0.1:8000", server.url), namespace)
    assert namespace["result"].actions.shape == (1, 2)
