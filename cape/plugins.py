"""Plug-in discovery: a registry package imports its own modules once, and each registers itself."""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Iterable


def import_modules(package: str, path: Iterable[str], skip: frozenset[str] = frozenset()) -> None:
    """Import every module of `package` (its `__path__`) but the private ones and those in `skip`."""
    for module in pkgutil.iter_modules(path):
        if module.name not in skip and not module.name.startswith("_"):
            importlib.import_module(f"{package}.{module.name}")
