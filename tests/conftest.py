"""Shared test setup.

HF_HUB_OFFLINE is set before anything imports huggingface_hub/transformers: without it a missing
DINOv2 download retries for ~23 s instead of failing at once (docs/design.md §2).
"""

import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# MuJoCo picks its GL backend once, on import: a test that imports metaworld (`importorskip`) before the
# simulator wrapper would get GLFW, which needs a display. cape_sims.metaworld sets headless EGL first.
import cape_sims.metaworld  # noqa: F401

# Let a bare `pytest` (not only `python -m pytest`) import the in-tree packages.
_ROOT = str(Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)


import pytest  # noqa: E402


@pytest.fixture
def inductor_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Path:
    """One inductor cache for this test session (cape.compiled): never the user's, and a graph compiled by one
    test (the tiny preset at 1 x 16 x 3) loads in the next in seconds instead of compiling again."""
    from cape.compiled import CACHE_ENV

    path = tmp_path_factory.getbasetemp() / "inductor"
    monkeypatch.setenv(CACHE_ENV, str(path))
    return path
