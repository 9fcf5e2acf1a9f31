"""Plug-in discovery: the environment packages (cape/envs/<name>/) register their parts where they are needed.

An environment package registers, at import, each part with the registry that owns it: the environment itself
(`cape.envs.register_env`), its dynamics frame (`cape.dynamics.register_frame`), derived state features
(`cape.state.register_derived`) and hard negatives (`cape.data.negatives.register_hard_negatives`). Those
registries sit below `cape.envs`, so they cannot import it: each lookup calls `discover_environments()`, which
imports every package under cape/envs by name, once, and then the packages that other distributions declare
under the `cape.envs` entry-point group (a user's own environment, `pip install`ed).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Iterable
from importlib.metadata import entry_points
from pathlib import Path

__all__ = ["ENTRY_POINT_GROUP", "discover_environments", "import_modules"]

ENTRY_POINT_GROUP = "cape.envs"  # [project.entry-points."cape.envs"] name = "package.module"
_ENVS = ("cape.envs", Path(__file__).resolve().parent / "envs")
_discovered = False


def import_modules(package: str, path: Iterable[str], skip: frozenset[str] = frozenset(),
                   packages_only: bool = False) -> None:
    """Import every module of `package` (its `__path__`) but the private ones and those in `skip`; with
    `packages_only`, its sub-packages alone."""
    for module in pkgutil.iter_modules(path):
        if module.name not in skip and not module.name.startswith("_") and (module.ispkg or not packages_only):
            importlib.import_module(f"{package}.{module.name}")


def discover_environments() -> None:
    """Import the environment packages once (built-in, then entry points): each registers its parts."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    name, path = _ENVS
    import_modules(name, [str(path)], packages_only=True)
    for point in entry_points(group=ENTRY_POINT_GROUP):
        importlib.import_module(point.value)
