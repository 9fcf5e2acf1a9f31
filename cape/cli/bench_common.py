"""Options every `cape bench` speed table shares, and the bridge from parsed arguments to a bench's options.

The benches (`cape/bench/`) take typed, frozen options dataclasses; their field defaults are the parsers'
defaults, so each default is written once, there."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from cape.bench.options import BenchOptions
from cape.cli.common import options
from cape.threads import threads_arg

T = TypeVar("T")
COMMON = BenchOptions()  # the shared options' defaults


def add_common(p: argparse.ArgumentParser) -> None:
    """Options every `cape bench` speed table shares (the fields of `BenchOptions`)."""
    p.add_argument("--device", default=COMMON.device, help="cpu | cuda")
    p.add_argument("--threads", type=threads_arg, default=COMMON.threads,
                   help="torch CPU threads: a count (default: torch's) or 'auto' (cape/threads.py)")
    p.add_argument("--seed", type=int, default=COMMON.seed)
    p.add_argument("--json", type=Path, default=COMMON.json, help="also write the table as JSON here")


def command(cls: type[T], run: Callable[[T], int]) -> Callable[[argparse.Namespace], int]:
    """A bench sub-command's `func`: its options built from the parsed arguments (refused values raise
    ValueError, which `cape` reports in one line), then the bench run on them."""
    return lambda args: run(options(cls, args))


def non_negative(text: str) -> int:
    """argparse type of a count that may be 0 (refused at parse time, with the usage)."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value}: must be >= 0")
    return value
