"""One router per endpoint group: plan, embeddings (encode/predict/retrieve), info, health (+ metrics).

`routers()` finds them: every module of this package with a `router` is served, so a new endpoint group is
one new module. Routers under /v1 are the API (the Bearer key, service.auth); the others are open.
"""

from __future__ import annotations

import importlib
import pkgutil

from fastapi import APIRouter

# The order of the OpenAPI document and /docs: the planner first, then the building blocks; others by name.
_FIRST = ("plan", "embeddings", "info", "health")


def routers() -> list[APIRouter]:
    names = sorted((m.name for m in pkgutil.iter_modules(__path__)),
                   key=lambda n: (_FIRST.index(n) if n in _FIRST else len(_FIRST), n))
    modules = [importlib.import_module(f"{__name__}.{name}") for name in names]
    return [m.router for m in modules if isinstance(getattr(m, "router", None), APIRouter)]
