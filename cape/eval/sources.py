"""What every evaluation reads: the checkpoint, its environment, held-out episodes, and JSON results.

Held-out episodes are generated from a seed with an environment's scripted policy (PushT's unless one is
named), so any seed is a fresh test set (the demo model trains on `cape data pusht --seed 0`: use another).
"""

from __future__ import annotations

from dataclasses import dataclass

from cape.checkpoint import data_info
from cape.data.format import Dataset, Episode
from cape.envs import Env, EnvSpec, Trajectory, env_of_model, get_env, registered
from cape.envs.base import episode_seeds
from cape.errors import CapeInputError
from cape.model import CapeModel


def data_image_size(model: CapeModel, requested: int | None) -> int:
    """Frame side the model was trained on (its checkpoint's data info), unless one is requested."""
    if requested:
        return requested
    return int(data_info(model).get("image_size", 96))


def env_for(model: CapeModel, env_name: str, image_size: int | None = None) -> Env:
    """Environment `env_name` at the model's frame size, once the model is known to plan its actions."""
    env = get_env(env_name)(data_image_size(model, image_size))
    check_fits(model, env.spec, env_name)
    return env


def check_fits(model: CapeModel, spec: EnvSpec, env_name: str) -> None:
    """A model whose actions are not the environment's (their count, or the units its contract records) is
    refused in one line naming the environment it was trained on and the model to use."""
    contract = model.action_contract
    names, wanted = model.config.action_names, spec.action_names
    if len(names) == len(wanted) and (contract is None or contract.units == spec.action_units):
        return
    trained = env_of_model(model)
    bundled = registered(env_name).bundled_model
    fix = (f"leave --checkpoint out for the bundled `{bundled}` model" if bundled
           else f"train one on `cape data {env_name}` data")
    raise CapeInputError(f"the checkpoint plans {len(names)}-dim actions ({', '.join(names)})"
                         f"{f', trained on {trained}' if trained else ''}; {spec.title} takes {len(wanted)} "
                         f"({', '.join(wanted)}) in {spec.action_units!r}: {fix}", "checkpoint")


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
