"""Options every `cape bench` speed table shares."""

from __future__ import annotations

import argparse
from pathlib import Path

from cape.threads import threads_arg


def add_common(p: argparse.ArgumentParser) -> None:
    """Options every `cape bench` speed table shares."""
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.add_argument("--threads", type=threads_arg, default=None,
                   help="torch CPU threads: a count (default: torch's) or 'auto' (cape/threads.py)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the table as JSON here")


def non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value}: must be >= 0")
    return value
