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
