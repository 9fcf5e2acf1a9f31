"""The `cape` command: `cape serve | plan | train | data | eval | bench ...`."""

from __future__ import annotations

import argparse
import sys

from cape.allocator import keep_freed_memory
from cape.cli import bench, data, evaluate, plan, serve, train
from cape.errors import CapeError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cape", description="CAPE world-model planning: train, evaluate, serve.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (serve, plan, train, data, evaluate, bench):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # every command runs forwards in a loop (cape/allocator.py)
    try:
        return int(args.func(args) or 0)
    except (CapeError, ValueError, FileNotFoundError) as exc:
        print(f"cape {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
