"""clients/examples/robot_loop.py runs against a real server and prints its latency budget."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.integration


@pytest.mark.parametrize("camera", ["synthetic", "pusht"])
def test_robot_loop(server, camera: str) -> None:
    cmd = [sys.executable, str(ROOT / "clients/examples/robot_loop.py"), "--url", server.url, "--steps", "4",
           "--replan-every", "2", "--horizon", "3", "--samples", "16", "--iterations", "2", "--no-sleep",
           "--camera", camera]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.count("step ") >= 4 and "| queued" in out.stdout and "server " in out.stdout
    assert re.search(r"latency budget: 200 ms per step; \d of 4 steps over budget", out.stdout)  # timing varies
