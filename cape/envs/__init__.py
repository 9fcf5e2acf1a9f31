"""Environments as plug-ins: the `Env` protocol (cape/envs/base.py) and the registry of environments.

Each environment is one package here (cape/envs/<name>/: the env, its scripted data policy, dynamics frame,
derived state features, anything of its own) that registers its parts at import, found without a list
elsewhere: the first lookup imports every package here (`cape.plugins.discover_environments`). An
environment defined elsewhere (a test, a user's package, or an entry point of the `cape.envs` group)
registers the same way. `cape data ENV`, `cape eval mpc --env ENV` and
`cape eval ranking --env ENV` take their choices from `env_names()`.

    register_env("pusht", PushT)          # cape/envs/pusht/env.py
    env = get_env("pusht")(image_size=96)  # factory(image_size, hold_steps=None) -> Env
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from cape.checkpoint import data_info
from cape.envs.base import Baseline, DoNothing, Env, EnvSpec, EnvState, Policy, RunnerExport, Trajectory
from cape.errors import CapeInputError
from cape.model import CapeModel
from cape.plugins import discover_environments

__all__ = ["Baseline", "DoNothing", "Env", "EnvFactory", "EnvSpec", "EnvState", "Policy", "Registered", "RunnerExport",
           "Trajectory", "env_names", "env_of_generator", "env_of_model", "env_tasks", "get_env", "register_env",
           "registered", "spec_of_units"]

EnvFactory = Callable[..., Env]  # (image_size: int, hold_steps: int | None = None) -> Env


@dataclass(frozen=True)
class Registered:
    factory: EnvFactory
    summary: str  # the one-line help of `cape data NAME`
    extras: tuple[str, ...]  # the `cape[...]` extras its simulator needs (checked before a command starts)
    bundled_model: str = ""  # the `cape.BUNDLED_MODELS` entry trained on it: `--env NAME`'s default checkpoint
    # (family, task): also `cape data FAMILY --task TASK` (Meta-World's ("metaworld", "push-v3")); "" none
    task: tuple[str, str] | None = None


_REGISTRY: dict[str, Registered] = {}


def register_env(name: str, factory: EnvFactory, summary: str = "", extras: tuple[str, ...] = (),
                 bundled_model: str = "", task: tuple[str, str] | None = None) -> None:
    """Make `factory` the environment `name` (`--env name`, `cape data name`); `bundled_model`: the bundled
    model trained on it (the default `--checkpoint` of `cape eval ... --env name`); `task`: (family, task), the
    spelling `cape data family --task task` of the same environment."""
    if not name.replace("-", "_").isidentifier() or name != name.lower():
        raise ValueError(f"environment name {name!r}: must be a lower-case identifier, hyphens allowed (it is a "
                         "command-line choice)")
    known = _REGISTRY.get(name)
    if known is not None and known.factory is not factory:
        raise ValueError(f"environment {name!r} is already registered ({known.factory!r}): pick another name")
    _REGISTRY[name] = Registered(factory, summary or f"generate {name} trajectories", tuple(extras), bundled_model,
                                 task)


def registered(name: str) -> Registered:
    discover_environments()
    if name not in _REGISTRY:
        raise CapeInputError(f"unknown environment {name!r}: known are {env_names()} (register one with "
                             "cape.envs.register_env)", "env")
    return _REGISTRY[name]


def get_env(name: str) -> EnvFactory:
    """The factory of environment `name`."""
    return registered(name).factory


def _specs() -> dict[str, EnvSpec]:
    """name -> spec of the registered environments whose factory carries one (a class's `spec`), by name."""
    discover_environments()
    specs = {name: getattr(entry.factory, "spec", None) for name, entry in sorted(_REGISTRY.items())}
    return {name: spec for name, spec in specs.items() if spec is not None}


def spec_of_units(units: str) -> EnvSpec | None:
    """The spec of the registered environment whose actions are in `units` (a dataset's recorded contract)."""
    return next((s for s in _specs().values() if s.action_units == units), None)


def env_of_generator(generator: str | None) -> str | None:
    """The registered environment whose datasets record `generator` (the first by name), else None."""
    return next((name for name, spec in _specs().items() if spec.generator == generator), None)


def env_of_model(model: CapeModel) -> str | None:
    """The environment a model's data came from: its contract's, or (a checkpoint from before the contract
    recorded it, e.g. the bundled models) the one its data's generator belongs to."""
    if model.action_contract is not None and model.action_contract.env:
        return model.action_contract.env
    return env_of_generator(data_info(model).get("generator"))


def env_tasks() -> dict[str, dict[str, str]]:
    """family -> {task: environment name}, of the environments registered with a `task`."""
    discover_environments()
    out: dict[str, dict[str, str]] = {}
    for name, entry in sorted(_REGISTRY.items()):
        if entry.task is not None:
            out.setdefault(entry.task[0], {})[entry.task[1]] = name
    return out


def env_names() -> list[str]:
    discover_environments()
    return sorted(_REGISTRY)
