"""`cape serve`: start the HTTP planning service (see service/)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="start the HTTP planning server")
    p.add_argument("--host", default=None)
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--checkpoint", default=None, help="default: the bundled demo checkpoint")
    p.set_defaults(func=_serve)


def _serve(args: argparse.Namespace) -> int:
    raise NotImplementedError("cape serve is being written")
