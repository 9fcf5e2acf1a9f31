"""The client package installs into a clean virtual environment (no torch, no cape) and plans.

pip fetches httpx, numpy, pillow and pydantic from the configured index; ~30 s here, hence `slow`.
The package is copied first: pip builds a local directory in place and would leave build/ in the tree.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = textwrap.dedent("""
    import importlib.util, sys
    import numpy as np
    from cape_client import CapeClient, MPCController
    assert importlib.util.find_spec("torch") is None, "torch is importable"
    assert importlib.util.find_spec("cape") is None, "cape is importable"
    frame = np.zeros((32, 32, 3), np.uint8); goal = frame.copy(); goal[8:16, 8:16] = 255
    with CapeClient(sys.argv[1]) as client:
        result = client.plan(frame, goal, horizon=2, steps=1, seed=0)
        action = MPCController(client, goal, replan_every=1, horizon=2).act(frame)
    assert "torch" not in sys.modules
    print("actions", result.actions.shape, action.shape)
""")


@pytest.mark.slow
@pytest.mark.integration
def test_clean_venv_install_plans_without_torch(server, tmp_path: Path) -> None:
    src = tmp_path / "cape-client"
    shutil.copytree(ROOT / "clients/python", src, ignore=shutil.ignore_patterns("*.egg-info", "build", "__pycache__"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q", str(src)], capture_output=True, text=True,
                         timeout=600, check=False)
    assert pip.returncode == 0, pip.stderr[-3000:]
    torch = subprocess.run([str(py), "-c", "import torch"], capture_output=True, text=True, check=False)
    assert torch.returncode != 0 and "No module named 'torch'" in torch.stderr
    run = subprocess.run([str(py), "-c", SCRIPT, server.url], capture_output=True, text=True, timeout=120,
                         check=False, cwd=tmp_path)  # cwd: not the repo, so nothing in-tree is importable
    assert run.returncode == 0, run.stderr[-3000:]
    assert "actions (1, 2) (2,)" in run.stdout
