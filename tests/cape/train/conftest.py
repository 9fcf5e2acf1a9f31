"""A small synthetic native dataset whose future depends on the actions: a dot moved by its actions."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cape.data import DatasetMeta, write_dataset


def dot_dataset(path: Path, episodes: int = 24, length: int = 12, size: int = 16, seed: int = 0,
                with_state: bool = False) -> Path:
    """Frames: a bright 3x3 dot on a dark background at position p_t; p_{t+1} = clip(p_t + a_t).

    with_state: a `state` column (x, y, and the angle of the dot about the centre) named in the metadata."""
    rng = np.random.default_rng(seed)
    frames, actions, ends, states = [], [], [], []
    for _ in range(episodes):
        pos = rng.uniform(3, size - 4, 2)
        acts = rng.uniform(-2.5, 2.5, (length, 2)).astype(np.float32)
        for t in range(length):
            img = np.full((size, size, 3), 20, np.uint8)
            x, y = np.round(pos).astype(int)
            img[y - 1:y + 2, x - 1:x + 2] = (250, 200, 60)
            frames.append(img)
            states.append([pos[0], pos[1], np.arctan2(pos[1] - size / 2, pos[0] - size / 2)])
            pos = np.clip(pos + acts[t], 1, size - 2)
        actions.append(acts)  # the last row of each episode has no successor and is ignored
        ends.append(length * (len(ends) + 1))
    info = {"generator": "dot", **({"state_names": ["dot_x", "dot_y", "polar_angle"]} if with_state else {})}
    meta = DatasetMeta(action_names=("dx", "dy"), action_units="px", fps=10.0, info=info)
    state = np.asarray(states, np.float32) if with_state else None
    return write_dataset(path, np.stack(frames), np.concatenate(actions), np.asarray(ends), meta, state=state)


@pytest.fixture(scope="session")
def dot_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return dot_dataset(tmp_path_factory.mktemp("dot") / "dot.safetensors")


@pytest.fixture(scope="session")
def dot_state_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return dot_dataset(tmp_path_factory.mktemp("dot_state") / "dot.safetensors", with_state=True)


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """Tiny models run faster on one intra-op thread; two threads on 2 busy cores were 10x slower here."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
