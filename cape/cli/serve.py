"""`cape serve`: start the HTTP planning service (see service/ and docs/service.md).

Settings come from the environment (CAPE_*, see service/settings.py); --host, --port, --checkpoint and
--dtype override them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cape.dtype import DTYPE_REQUESTS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="start the HTTP planning server")
    p.add_argument("--host", default=None, help="default: CAPE_HOST or 127.0.0.1 (0.0.0.0 exposes it)")
    p.add_argument("--port", type=int, default=None, help="default: CAPE_PORT or 8000")
    p.add_argument("--checkpoint", default=None, help="default: CAPE_CHECKPOINT or the bundled demo checkpoint")
    p.add_argument("--dtype", choices=DTYPE_REQUESTS, default=None,
                   help="default: CAPE_DTYPE or auto (bf16 on CUDA and on CPUs with native bf16 matmul, else fp32)")
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    from service.app import serve  # lazy: fastapi and uvicorn are the `serve` extra
    from service.settings import Settings

    overrides = {k: v for k in ("host", "port", "checkpoint", "dtype") if (v := getattr(args, k)) is not None}
    settings = Settings(**overrides)  # init arguments win over the environment in pydantic-settings
    _check_checkpoint(Path(settings.checkpoint))
    serve(settings)
    return 0


def _check_checkpoint(path: Path) -> None:
    """Fail before binding the port: a server that can never become ready helps nobody."""
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist (fix: pass --checkpoint PATH or set "
                                "CAPE_CHECKPOINT; the bundled demo checkpoint ships with trained releases)")
