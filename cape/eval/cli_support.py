"""The command-line plumbing every `cape eval` command shares: options, the checkpoint, held-out episodes.

Without `--data`, held-out episodes are generated from `--seed` with an environment's scripted policy (PushT's
unless one is named), so any seed is a fresh test set (the demo model trains on `cape data pusht --seed 0`:
use another seed).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from cape_client.mpc import nan_to_none

from cape import BUNDLED_MODELS, DEMO_CHECKPOINT
from cape.atomic import write_text_atomic
from cape.checkpoint import load_checkpoint
from cape.data.format import Dataset, Episode, open_dataset
from cape.envs import Env, EnvSpec, Trajectory, env_names, get_env, registered
from cape.envs.base import episode_seeds
from cape.errors import CapeInputError, CheckpointError
from cape.model import CapeModel
from cape.threads import ThreadSetting, install, threads_arg

DEFAULT_SEED = 1  # not the training data's seed 0


def default_checkpoint(args: argparse.Namespace) -> None:
    """An unset --checkpoint becomes the bundled model of --env (`register_env(bundled_model=...)`), else the
    demo: a newcomer's `cape eval mpc --env metaworld-reach` plans with the arm model, not PushT's."""
    if getattr(args, "checkpoint", DEMO_CHECKPOINT) is None:
        name = registered(args.env).bundled_model if getattr(args, "env", None) else ""
        args.checkpoint = BUNDLED_MODELS.get(name, DEMO_CHECKPOINT)


def add_common_args(p: argparse.ArgumentParser, episodes: int, data: bool = True) -> None:
    """`data=False` for the simulator-based evaluations: they set the simulator to each start and goal state,
    which a dataset file (frames and actions) does not hold, so they offer no --data."""
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="model (default: the bundled model trained on --env: pusht's, or the arm's for Meta-World)")
    p.add_argument("--env", default="pusht", choices=env_names(),
                   help="the environment (cape/envs) whose held-out episodes are generated" + (" (not read with "
                        "--data)" if data else ""))
    if data:
        p.add_argument("--data", type=Path, default=None,
                       help="native dataset of held-out episodes (default: generate --env episodes from --seed)")
    p.add_argument("--episodes", type=int, default=episodes, help="held-out episodes to evaluate")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the generated episodes and the planner")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument("--threads", type=threads_arg, default=None,
                   help="torch CPU threads: a count (default: torch's; fixed, so figures replay exactly) or 'auto' "
                        "(chosen per CEM iteration from measured speed, calm beside a busy neighbour)")
    p.add_argument("--image-size", type=int, default=None,
                   help="side of generated frames (default: the checkpoint's training data, else 96)")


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


def held_out(args: argparse.Namespace, model: CapeModel, steps: int) -> tuple[Dataset | EpisodeList, list[int]]:
    """The episodes to evaluate: the first `--episodes` of `--data` (a file of held-out episodes: not the
    training file, whose validation split is random), or freshly generated ones."""
    if args.data is not None:
        ds = open_dataset(args.data)
        return ds, list(range(min(args.episodes, ds.num_episodes)))
    size = data_image_size(model, args.image_size)
    check_fits(model, registered(args.env).factory.spec, args.env)
    return generate_episodes(args.seed, args.episodes, steps, size, args.env), list(range(args.episodes))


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
