"""Environments as plug-ins: the `Env` protocol (cape/envs/base.py) and the registry of environments.

A module of this package that calls `register_env(name, factory)` at import is found without a list
elsewhere: the first lookup imports every module here. An environment defined elsewhere (a test, a user's
package) registers the same way before the command runs. `cape data ENV`, `cape eval mpc --env ENV` and
`cape eval ranking --env ENV` take their choices from `env_names()`.

    register_env("pusht", PushT)          # cape/envs/pusht.py
    env = get_env("pusht")(image_size=96)  # factory(image_size, hold_steps=None) -> Env
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from cape.envs.base import Baseline, DoNothing, Env, EnvSpec, EnvState, Policy, RunnerExport, Trajectory
from cape.errors import CapeInputError
from cape.plugins import import_modules

__all__ = ["Baseline", "DoNothing", "Env", "EnvFactory", "EnvSpec", "EnvState", "Policy", "Registered", "RunnerExport",
           "Trajectory", "env_names", "get_env", "register_env", "registered"]

EnvFactory = Callable[..., Env]  # (image_size: int, hold_steps: int | None = None) -> Env


@dataclass(frozen=True)
class Registered:
    factory: EnvFactory
    summary: str  # the one-line help of `cape data NAME`
    extras: tuple[str, ...]  # the `cape[...]` extras its simulator needs (checked before a command starts)
    bundled_model: str = ""  # the `cape.BUNDLED_MODELS` entry trained on it: `--env NAME`'s default checkpoint


_REGISTRY: dict[str, Registered] = {}
_NOT_ENVS = frozenset({"base"})  # modules of this package that define no environment
_discovered = False


def register_env(name: str, factory: EnvFactory, summary: str = "", extras: tuple[str, ...] = (),
                 bundled_model: str = "") -> None:
    """Make `factory` the environment `name` (`--env name`, `cape data name`); `bundled_model`: the bundled
    model trained on it (the default `--checkpoint` of `cape eval ... --env name`)."""
    if not name.replace("-", "_").isidentifier() or name != name.lower():
        raise ValueError(f"environment name {name!r}: must be a lower-case identifier, hyphens allowed (it is a "
                         "command-line choice)")
    known = _REGISTRY.get(name)
    if known is not None and known.factory is not factory:
        raise ValueError(f"environment {name!r} is already registered ({known.factory!r}): pick another name")
    _REGISTRY[name] = Registered(factory, summary or f"generate {name} trajectories", tuple(extras), bundled_model)


def registered(name: str) -> Registered:
    _discover()
    if name not in _REGISTRY:
        raise CapeInputError(f"unknown environment {name!r}: known are {env_names()} (register one with "
                             "cape.envs.register_env)", "env")
    return _REGISTRY[name]


def get_env(name: str) -> EnvFactory:
    """The factory of environment `name`."""
    return registered(name).factory


def env_names() -> list[str]:
    _discover()
    return sorted(_REGISTRY)


def _discover() -> None:
    """Import the built-in environment modules once: each registers itself."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    import_modules(__name__, __path__, _NOT_ENVS)
