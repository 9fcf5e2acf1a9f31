"""The options every `cape eval` command shares: the checkpoint (the bundled model of --env by default), the
environment, held-out episodes from --data or generated from --seed, threads and JSON output."""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

from cape import BUNDLED_MODELS, PUSHT_CHECKPOINT
from cape.data.format import Dataset, open_dataset
from cape.envs import env_names, registered
from cape.eval.sources import EpisodeList, check_fits, data_image_size, generate_episodes
from cape.model import CapeModel
from cape.threads import threads_arg

DEFAULT_SEED = 1  # not the training data's seed 0
T = TypeVar("T")


def options(cls: type[T], args: argparse.Namespace) -> T:
    """`cls` (a command's config dataclass: a bench's options, `cape data`'s generator config) from the parsed
    command line: each field from the option of its name, argparse's lists as the fields' tuples. A field with
    no option is an error here, not a default."""
    values: dict[str, Any] = {f.name: getattr(args, f.name) for f in fields(cls)}  # type: ignore[arg-type]
    return cls(**{name: tuple(v) if isinstance(v, list) else v for name, v in values.items()})


def default_checkpoint(args: argparse.Namespace) -> None:
    """An unset --checkpoint becomes the bundled model of --env (`register_env(bundled_model=...)`), else the
    demo: a newcomer's `cape eval mpc --env metaworld-reach` plans with the arm model, not PushT's."""
    if getattr(args, "checkpoint", PUSHT_CHECKPOINT) is None:
        name = registered(args.env).bundled_model if getattr(args, "env", None) else ""
        args.checkpoint = BUNDLED_MODELS.get(name, PUSHT_CHECKPOINT)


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


def held_out(args: argparse.Namespace, model: CapeModel, steps: int) -> tuple[Dataset | EpisodeList, list[int]]:
    """The episodes to evaluate: the first `--episodes` of `--data` (a file of held-out episodes: not the
    training file, whose validation split is random), or freshly generated ones."""
    if args.data is not None:
        ds = open_dataset(args.data)
        return ds, list(range(min(args.episodes, ds.num_episodes)))
    size = data_image_size(model, args.image_size)
    check_fits(model, registered(args.env).factory.spec, args.env)
    return generate_episodes(args.seed, args.episodes, steps, size, args.env), list(range(args.episodes))
