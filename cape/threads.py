"""Adaptive torch threads: a CPU planner that stays calm when another process takes a core.

With OpenMP, every intra-op thread waits at a barrier for the slowest one; when a neighbour process holds
one of two cores, the thread without a core makes each forward several times slower than one thread alone
(docs/benchmarks.md, "A noisy neighbour"). No fixed count is right on both a quiet and a busy machine, so
`AdaptiveThreads` measures: it times every costed CEM iteration per unit of work at the thread count it
ran with, now and then tries a neighbouring count on the same work, and keeps the faster one. Probes back
off while they keep losing and come back at once when the current count gets much slower than it was.

    controller = AdaptiveThreads(most=2)
    with use_threads(controller):
        actions, info = plan(model, ctx, goal, cfg)   # every cost evaluation runs under the controller

`CAPE_THREADS=auto` (the server) and `--threads auto` (`cape plan`, `cape eval mpc`, `cape bench plan`)
install one; a number keeps torch's count fixed, as before.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

__all__ = ["AUTO", "DEFAULT_THREADS", "AdaptiveThreads", "ThreadSetting", "active", "controller_for", "describe",
           "install", "parse_threads", "threads_arg", "timed", "use_threads"]

AUTO = "auto"
ThreadSetting = int | str  # a fixed count, or AUTO
DEFAULT_THREADS: ThreadSetting = AUTO  # the server's and every command's default (docs/benchmarks.md)


@dataclass(frozen=True)
class _Tuning:
    first_probe: int = 8  # iterations before the first probe of a neighbouring count
    longest_gap: int = 512  # probes that keep losing back off to at most this many iterations apart
    margin: float = 0.95  # a probe must be this much faster (per unit of work) to take over
    drift: float = 2.0  # the current count's mean this much above its level since the last probe -> probe now
    smoothing: float = 0.3  # weight of a new timing in the running mean


@dataclass
class AdaptiveThreads:
    """Chooses torch's intra-op thread count per costed iteration from measured seconds per unit of work."""

    most: int
    tuning: _Tuning = field(default_factory=_Tuning)
    current: int = field(init=False, default=0)  # starts at `most`; always one of `ladder()`
    _ladder: tuple[int, ...] = field(init=False, default=())
    _mean: dict[tuple[int, int], float] = field(default_factory=dict)  # (work, threads) -> s per unit
    _level: dict[tuple[int, int], float] = field(default_factory=dict)  # lowest mean since the last probe
    _gap: int = 0
    _until_probe: int = 0
    _probe_index: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        if self.most < 1:
            raise ValueError(f"AdaptiveThreads(most={self.most}): must be >= 1 (the cores torch may use)")
        self.current = self.most
        self._ladder = tuple(sorted({self.most, *(2**i for i in range(self.most.bit_length()) if 2**i < self.most)}))
        self._gap = self._until_probe = self.tuning.first_probe

    def ladder(self) -> list[int]:
        """The counts tried: 1, 2, 4, ... up to `most`, and `most` itself."""
        return list(self._ladder)

    def choose(self, work: int) -> int:
        """The count for the next `work` units: the current one, or a neighbour when a probe is due."""
        with self._lock:
            # a probe is compared with the current count on the same work, so that must be timed first
            if self._until_probe > 0 or len(self._ladder) == 1 or (work, self.current) not in self._mean:
                return self.current
            return self._neighbour(fewer=self._until_probe < 0)

    def observe(self, threads: int, seconds: float, work: int) -> None:
        """Record that `work` units took `seconds` at `threads`; switch, back off or re-probe."""
        per_unit = seconds / max(work, 1)
        with self._lock:
            key = (work, threads)
            old = self._mean.get(key)
            if threads == self.current:
                self._mean[key] = mean = per_unit if old is None else old + self.tuning.smoothing * (per_unit - old)
                self._level[key] = min(self._level.get(key, mean), mean)
                self._after_current(key)
            else:
                self._mean[key] = per_unit  # a probe's last timing is news; its mean from long ago is not
                self._after_probe(work, threads)

    def _neighbour(self, fewer: bool) -> int:
        ladder = self._ladder
        i = ladder.index(self.current)
        if fewer and i > 0:
            return ladder[i - 1]
        options = [ladder[j] for j in (i - 1, i + 1) if 0 <= j < len(ladder)]
        self._probe_index += 1
        return options[self._probe_index % len(options)]

    def _after_current(self, key: tuple[int, int]) -> None:
        self._until_probe -= 1
        # Much slower than before means a neighbour took cores: then fewer threads, not more, can help.
        # The level is the smoothed time, not the fastest single one, so jitter alone does not probe.
        if self.current > 1 and self._mean[key] > self.tuning.drift * self._level[key]:
            self._until_probe = -1

    def _after_probe(self, work: int, threads: int) -> None:
        mine = self._mean.get((work, self.current))
        if mine is None or self._mean[(work, threads)] < self.tuning.margin * mine:
            self.current = threads
            self._gap = self.tuning.first_probe
        else:
            self._gap = min(2 * self._gap, self.tuning.longest_gap)
        self._level.pop((work, self.current), None)  # the current count's level starts again from here
        self._until_probe = self._gap


_ACTIVE: AdaptiveThreads | None = None


def active() -> AdaptiveThreads | None:
    """The controller installed by `use_threads`, if any."""
    return _ACTIVE


@contextmanager
def use_threads(controller: AdaptiveThreads | None) -> Iterator[AdaptiveThreads | None]:
    """Run the block's CEM cost evaluations under `controller` (None: torch's count stays fixed)."""
    global _ACTIVE
    previous, _ACTIVE = _ACTIVE, controller
    try:
        yield controller
    finally:
        _ACTIVE = previous


def timed(costs: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[torch.Tensor], torch.Tensor]:
    """Wrap a CEM cost function cand (B, N, H, A) -> (B, N) so the active controller sets and times it."""
    controller = _ACTIVE
    if controller is None:
        return costs

    def run(cand: torch.Tensor) -> torch.Tensor:
        work = cand.shape[0] * cand.shape[1] * cand.shape[2]
        threads = controller.choose(work)
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        out = costs(cand)
        controller.observe(threads, time.perf_counter() - t0, work)
        return out

    return run


def parse_threads(value: str | int | None, where: str) -> ThreadSetting | None:
    """'auto', a positive count or None -> the setting; anything else names `where` and the choices."""
    if value is None or value == AUTO:
        return value
    try:
        count = int(value)
    except (TypeError, ValueError):
        count = 0
    if count < 1:
        raise ValueError(f"{where}={value!r}: use 'auto' or a thread count >= 1")
    return count


def threads_arg(value: str) -> ThreadSetting:
    """argparse type of every `--threads`: 'auto' or a count >= 1."""
    try:
        setting = parse_threads(value, "--threads")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    assert setting is not None
    return setting


def install(setting: ThreadSetting | None) -> AdaptiveThreads | None:
    """For the whole process (a CLI command, the server's worker): a fixed count now, or AUTO's controller."""
    global _ACTIVE
    _ACTIVE = controller_for(setting)
    return _ACTIVE


def describe(setting: ThreadSetting | None = None) -> str:
    """What costed forwards run with: 'auto (now N)' under a controller, else the fixed count (tables, /v1/info).

    torch's count is per thread, so a caller on another thread than the planner's passes the setting."""
    if _ACTIVE is not None:
        return f"{AUTO} (now {_ACTIVE.current})"
    return str(setting if setting not in (None, AUTO) else torch.get_num_threads())


def controller_for(setting: ThreadSetting | None) -> AdaptiveThreads | None:
    """AUTO -> a controller over the cores torch may use; a fixed count is set now and None returned."""
    if setting == AUTO:
        return AdaptiveThreads(most=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                               else torch.get_num_threads())
    if setting is not None:
        torch.set_num_threads(int(setting))
    return None
