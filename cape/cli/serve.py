"""`cape serve`: start the HTTP planning service (see service/ and docs/service.md).

Settings come from the environment (CAPE_*, see service/settings.py); --host, --port, --checkpoint and
--dtype override them. Several models: CAPE_CHECKPOINTS=pusht=PATH,arm=PATH (docs/service.md).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cape.dtype import DTYPE_REQUESTS
from cape.errors import CapeError

if TYPE_CHECKING:
    from service.settings import Settings


class SettingsError(CapeError, ValueError):
    """A CAPE_* variable (or the flag that overrides it) holds a value the server cannot start with."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="start the HTTP planning server")
    p.add_argument("--host", default=None, help="default: CAPE_HOST or 127.0.0.1 (0.0.0.0 exposes it)")
    p.add_argument("--port", type=int, default=None, help="default: CAPE_PORT or 8000")
    p.add_argument("--checkpoint", default=None, help="default: CAPE_CHECKPOINT or the bundled demo checkpoint")
    p.add_argument("--dtype", choices=DTYPE_REQUESTS, default=None,
                   help="default: CAPE_DTYPE or auto (bf16 on CUDA and on CPUs with native bf16 matmul, else fp32)")
    p.add_argument("--compile", action="store_true", default=None,
                   help="compile the predictor for each model's default plan at start (CAPE_COMPILE=1; "
                        "docs/service.md): faster latent plans at H = 5, a slower first start")
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    from cape.checkpoint import check_checkpoint_path
    from service.app import serve  # lazy: fastapi and uvicorn are the `serve` extra

    names = ("host", "port", "checkpoint", "dtype", "compile")
    overrides = {k: v for k in names if (v := getattr(args, k)) is not None}
    settings = _settings(overrides)
    # Fail before binding the port: a server that can never become ready helps nobody.
    fix = ("pass --checkpoint PATH or set CAPE_CHECKPOINT; the bundled demo checkpoint ships with trained releases"
           if not settings.checkpoints else "correct its CAPE_CHECKPOINTS entry")
    for name, path in settings.model_paths.items():
        check_checkpoint_path(Path(path), fix if len(settings.model_paths) == 1 else f"{fix} for {name!r}")
    serve(settings)
    return 0


def _settings(overrides: dict[str, object]) -> Settings:
    """The settings, or one line naming each bad value (pydantic's own text spans lines and links its docs)."""
    from pydantic import ValidationError

    from service.settings import Settings

    try:
        return Settings(**overrides)  # init arguments win over the environment in pydantic-settings
    except ValidationError as exc:
        raise SettingsError("; ".join(_error_line(e) for e in exc.errors())) from None


def _error_line(error: Mapping[str, Any]) -> str:
    msg = str(error["msg"]).removeprefix("Value error, ")
    if msg.startswith("CAPE_"):  # our validators name the variable themselves
        return msg
    name = "CAPE_" + "_".join(str(part) for part in error["loc"]).upper()
    return f"{name}={error['input']!r}: {msg}"
