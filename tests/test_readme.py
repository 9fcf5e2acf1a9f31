"""Every ```python block of README.md runs as written; client blocks against a real server on loopback."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.support.live import IsolatedSettings, LiveServer, tiny_checkpoint_at

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
URL = "http://127.0.0.1:8000"


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    ckpt = tiny_checkpoint_at(tmp_path_factory.mktemp("readme") / "tiny.safetensors")
    server = LiveServer(IsolatedSettings(checkpoint=ckpt, threads=1, default_samples=32, default_iterations=3,
                                         default_elites=8)).start()
    yield server
    server.stop()


def test_readme_has_python_blocks() -> None:
    assert len(BLOCKS) >= 2


@pytest.mark.integration
@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_block_runs(index: int, live: LiveServer, tmp_path: Path,
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    code = BLOCKS[index]
    monkeypatch.chdir(ROOT)  # as a user runs them: from the repository root, on the shipped frames
    code = code.replace(URL, live.url).replace(URL.replace("http", "ws"), live.url.replace("http", "ws"))
    exec(compile(code, f"README.md block {index}", "exec"), {})


def test_the_shipped_frames_are_the_documented_pusht_episode() -> None:
    """clients/examples/{frame,goal}.png: seed 100's first block-moving held-out episode, start and goal,
    pixel for pixel as the generator renders them (so the README's claim about them stays true)."""
    from cape.envs.pusht import PushT
    from cape.eval.episodes import make_episodes

    sim = PushT(image_size=96, hold_steps=5)
    ep = next(e for e in make_episodes(sim, 100, 8) if e.block_moving)
    sim.set_state(ep.start)
    for name, expected in (("frame", sim.render()), ("goal", ep.goal_frame)):
        path = ROOT / "clients" / "examples" / f"{name}.png"
        assert path.stat().st_size < 8_000
        assert np.array_equal(np.asarray(Image.open(path).convert("RGB")), expected), name
