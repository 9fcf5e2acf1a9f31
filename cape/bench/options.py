"""What every `cape bench` speed table is told, as typed, frozen options (no command line here: cape/cli/).

Each benchmark takes one options dataclass (`PredictBench`, `PlanBench`, `EnginesBench`, `ServeBench`) whose
field defaults are the command's defaults: the parsers read them, so a default is written once. A bad value
is refused when the options are built, naming the field, the value and the limit.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from cape.threads import ThreadSetting, parse_threads

__all__ = ["BenchOptions", "at_least", "each_at_least", "each_one_of", "one_of"]


def _refuse(owner: object, name: str, why: str) -> ValueError:
    """The error for a refused field: the options' class, the field, its value and why (the limit)."""
    return ValueError(f"{type(owner).__name__}.{name}={getattr(owner, name)!r}: {why}")


def at_least(owner: object, name: str, low: float, limit: str | None = None, whole: bool = True) -> None:
    """`owner.name` is an integer (`whole`, else any number) >= `low`; `limit` names the bound's field."""
    value = getattr(owner, name)
    kind = int if whole else int | float
    if isinstance(value, bool) or not isinstance(value, kind) or value < low:
        bound = f"{limit} ({low})" if limit else low
        raise _refuse(owner, name, f"must be {'an integer' if whole else 'a number'} >= {bound}")


def each_at_least(owner: object, name: str, low: int) -> None:
    """`owner.name` is a non-empty tuple of integers, each >= `low` (a bench needs one cell at least)."""
    values = getattr(owner, name)
    if not isinstance(values, tuple) or not values or not all(isinstance(v, int) and v >= low for v in values):
        raise _refuse(owner, name, f"must be a non-empty tuple of integers >= {low}")


def one_of(owner: object, name: str, choices: Collection[Any]) -> None:
    """`owner.name` is one of `choices`."""
    if getattr(owner, name) not in choices:
        raise _refuse(owner, name, f"must be one of {sorted(choices, key=str)}")


def each_one_of(owner: object, name: str, choices: Collection[str]) -> None:
    """`owner.name` is a non-empty tuple of names, each one of `choices`."""
    values = getattr(owner, name)
    if not isinstance(values, tuple) or not values or not set(values) <= set(choices):
        raise _refuse(owner, name, f"must be a non-empty tuple of {sorted(choices)}")


@dataclass(frozen=True, kw_only=True)
class BenchOptions:
    """Where and how a torch bench runs, and where its JSON goes (`cape bench predict | plan | engines`)."""

    device: str = "cpu"  # cpu | cuda
    threads: ThreadSetting | None = None  # torch's CPU threads: a count, 'auto' (cape/threads.py), None: torch's
    seed: int = 0
    json: Path | None = None  # also write the table as JSON here

    def __post_init__(self) -> None:
        if parse_threads(self.threads, f"{type(self).__name__}.threads") != self.threads:  # e.g. "2", not 2
            raise _refuse(self, "threads", "use 'auto', a thread count >= 1 or None")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise _refuse(self, "seed", "must be an integer")

    def recorded(self) -> dict[str, Any]:
        """The options as the JSON records them, so a table can be rerun: every field but the JSON's path (the
        bench's own first, then the shared ones, the command line's order)."""
        shared = [f.name for f in fields(BenchOptions)]
        names = [f.name for f in fields(self) if f.name not in shared] + shared
        return {name: getattr(self, name) for name in names if name != "json"}
