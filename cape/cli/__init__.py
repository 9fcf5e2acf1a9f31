"""The `cape` command: `cape serve | plan | train | data | eval | bench ...`."""

from __future__ import annotations

import argparse
import sys

from cape.allocator import keep_freed_memory
from cape.cli import bench, data, dynamics, evaluate, inverse, keypoints, plan, serve, train
from cape.cli.common import default_checkpoint
from cape.envs import registered
from cape.errors import CapeError
from cape.extras import missing_extra, require_extras

# The extras each command needs, checked before it starts (before any worker pool); the DINOv2 extra
# depends on the checkpoint and is reported when its import fails (cape/extras.py).
COMMAND_EXTRAS: dict[tuple[str, ...], tuple[str, ...]] = {
    ("serve",): ("serve",), ("bench", "serve"): ("serve",), ("bench", "engines"): ("engines",),
    ("data", "lerobot"): ("data",),
}  # and a command on an environment (`cape data ENV`, `--env ENV`) needs the extras it registered (cape/envs)
# these read --data when given, else generate --env's episodes (and need its simulator's extras)
GENERATES_UNLESS_DATA = {("eval", "retrieval"), ("eval", "actions"), ("eval", "probe")}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cape", description="CAPE world-model planning: train, evaluate, serve.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (serve, plan, train, dynamics, inverse, keypoints, data, evaluate, bench):
        module.register(sub)
    return parser


def command_path(args: argparse.Namespace) -> tuple[str, ...]:
    """("data", "pusht") for `cape data pusht ...`, ("train",) for `cape train ...`."""
    sub = getattr(args, f"{args.command}_command", None)
    return (args.command, sub) if sub else (args.command,)


def needed_extras(args: argparse.Namespace) -> tuple[str, ...]:
    path = command_path(args)
    reads_file = path in GENERATES_UNLESS_DATA and getattr(args, "data", None) is not None
    env = getattr(args, "env", None) if not reads_file else None
    # (`cape train --hard-negatives` renders with the data's simulator: a missing one is named by `missing_extra`)
    return COMMAND_EXTRAS.get(path, ()) + (registered(env).extras if env else ())


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # every command runs forwards in a loop (cape/allocator.py)
    name = "cape " + " ".join(command_path(args))
    try:
        require_extras(*needed_extras(args))
        if args.command == "eval":  # their --checkpoint defaults to the bundled model of their --env
            default_checkpoint(args)
        return int(args.func(args) or 0)
    except ModuleNotFoundError as exc:
        if (extra := missing_extra(exc)) is None:
            raise
        return _fail(name, extra)
    except (CapeError, ValueError, FileNotFoundError) as exc:
        return _fail(name, exc)


def _fail(name: str, exc: Exception) -> int:
    print(f"{name}: error: {exc}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
