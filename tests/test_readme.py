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


def _cape_commands(text: str) -> list[list[str]]:
    """Every `cape ...` command of the ```bash blocks of `text`, continuation lines joined, comments dropped."""
    import shlex

    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words[:1] == ["cape"]:
                commands.append(words[1:])
    return commands


def test_readme_cape_commands_parse_and_name_shipped_checkpoints() -> None:
    """Each `cape` command of README.md is one the CLI takes as written, and a checkpoint it names in the
    repository's own folders (cape/assets, checkpoints/) is there: a renamed file breaks no example silently.
    (docs/ abbreviate their commands with `...` and placeholders, so only the README is held to this.)"""
    from cape.cli import build_parser

    doc = "README.md"
    commands = _cape_commands((ROOT / doc).read_text())
    assert commands
    for argv in commands:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit:
            pytest.fail(f"{doc}: `cape {' '.join(argv)}` does not parse")
        path = getattr(args, "checkpoint", None) or getattr(args, "init", None)
        if path is not None and str(path).startswith(("cape/assets/", "checkpoints/")):
            assert (ROOT / path).is_file(), f"{doc}: `cape {' '.join(argv)}` names {path}, which is not shipped"
