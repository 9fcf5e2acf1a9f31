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
from importlib.metadata import entry_points
from pathlib import Path

__all__ = ["ENTRY_POINT_GROUP", "discover_environments"]

ENTRY_POINT_GROUP = "cape.envs"  # [project.entry-points."cape.envs"] name = "package.module"
ENVS_PATH = Path(__file__).resolve().parent / "envs"  # cape.envs, found by path: this module cannot import it
_discovered = False


def discover_environments() -> None:
    """Import the environment packages once (built-in, then entry points): each registers its parts."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    for module in pkgutil.iter_modules([str(ENVS_PATH)]):
        if module.ispkg and not module.name.startswith("_"):
            importlib.import_module(f"cape.envs.{module.name}")
    for point in entry_points(group=ENTRY_POINT_GROUP):
        importlib.import_module(point.value)
