"""What every evaluation reads: the checkpoint, its environment, held-out episodes, and JSON results.

Held-out episodes are generated from a seed with an environment's scripted policy (PushT's unless one is
named), so any seed is a fresh test set (the demo model trains on `cape data pusht --seed 0`: use another).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from cape_client.mpc import nan_to_none

from cape import DEMO_CHECKPOINT
from cape.atomic import write_text_atomic
from cape.checkpoint import load_checkpoint
from cape.data.format import Dataset, Episode
from cape.envs import Env, EnvSpec, Trajectory, get_env, registered
from cape.envs.base import episode_seeds
from cape.errors import CapeInputError, CheckpointError
from cape.model import CapeModel
from cape.threads import ThreadSetting, install


def load_model(path: Path, threads: ThreadSetting | None = None, bf16: bool = False) -> CapeModel:
    """The checkpoint in eval mode (weights cast to bf16 with `bf16`); a missing bundled demo gets a hint."""
    install(threads)
    if not path.is_file() and path == DEMO_CHECKPOINT:
        raise CheckpointError(f"the bundled demo checkpoint {path} is missing: reinstall cape, or train a model "
                              "(docs/training.md) and pass --checkpoint")
    model = load_checkpoint(path).eval()
    return model.cast(torch.bfloat16) if bf16 else model


def data_image_size(model: CapeModel, requested: int | None) -> int:
    """Frame side the model was trained on (its checkpoint's data info), unless one is requested."""
    if requested:
        return requested
    info = getattr(model, "checkpoint_info", None)
    data_info = info.metadata.get("data_info", {}) if info is not None else {}
    return int(data_info.get("image_size", 96))


def env_for(model: CapeModel, env_name: str, image_size: int | None = None) -> Env:
    """Environment `env_name` at the model's frame size, once the model is known to plan its actions."""
    env = get_env(env_name)(data_image_size(model, image_size))
    check_fits(model, env.spec, env_name)
    return env


def check_fits(model: CapeModel, spec: EnvSpec, env_name: str) -> None:
    """A model whose actions are not the environment's is refused in one line naming the model to use."""
    names, wanted = model.config.action_names, spec.action_names
    if len(names) == len(wanted):
        return
    info = getattr(model, "checkpoint_info", None)
    trained = (info.metadata.get("data_info", {}) if info is not None else {}).get("generator")
    bundled = registered(env_name).bundled_model
    fix = (f"leave --checkpoint out for the bundled `{bundled}` model" if bundled
           else f"train one on `cape data {env_name}` data")
    raise CapeInputError(f"the checkpoint plans {len(names)}-dim actions ({', '.join(names)})"
                         f"{f', trained on {trained} data' if trained else ''}; {spec.title} takes {len(wanted)} "
                         f"({', '.join(wanted)}): {fix}", "checkpoint")


@dataclass
class EpisodeList:
    """Generated episodes behind the same `episode(i)` / `num_episodes` interface as a native Dataset."""

    trajectories: list[Trajectory]
    spec: EnvSpec  # the generator's environment: its state names, generator name, action units and range

    @property
    def num_episodes(self) -> int:
        return len(self.trajectories)

    def episode(self, i: int) -> Episode:
        t = self.trajectories[i]
        return Episode(t.frames, t.actions, t.states)


def generate_episodes(seed: int, episodes: int, steps: int, image_size: int, env: str = "pusht") -> EpisodeList:
    """`episodes` scripted episodes of environment `env`, `steps` model steps each, reproducible from `seed`."""
    sim = get_env(env)(image_size)
    return EpisodeList([sim.scripted_episode(s, steps) for s in episode_seeds(seed, episodes)], sim.spec)


def action_units(source: Dataset | EpisodeList) -> str:
    return source.meta.action_units if isinstance(source, Dataset) else source.spec.action_units


def write_json(path: Path | None, data: dict[str, Any]) -> None:
    """`data` as JSON at `path`, atomically (a symlink at `path` is replaced, not written through)."""
    if path is None:
        return
    # NaN (e.g. a success rate over an empty subset) is not JSON: it is written as null.
    write_text_atomic(path, json.dumps(nan_to_none(data), indent=2, default=_jsonable, allow_nan=False) + "\n")
    print(f"wrote {path}")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
