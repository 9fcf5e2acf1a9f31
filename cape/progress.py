"""Progress bars: tqdm on a terminal, one plain line per interval when the output goes to a file or a pipe.

tqdm redraws its bar with carriage returns, so a log redirected to a file becomes one giant line; every
long loop in CAPE makes its bar through `progress_bar` instead.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

LINE_INTERVAL_S = 30.0  # seconds between plain lines: a few hundred lines for an hours-long run


class LineProgress:
    """tqdm's `update` / `set_postfix` / `close` / iteration, written as `desc: n/total (p %), rate, postfix` lines."""

    def __init__(self, iterable: Iterable[Any] | None = None, total: int | None = None, initial: int = 0,
                 desc: str = "", unit: str = "it", disable: bool = False, interval_s: float | None = None,
                 file: IO[str] | None = None) -> None:
        interval_s = LINE_INTERVAL_S if interval_s is None else interval_s  # read when made: settable
        if interval_s < 0:
            raise ValueError(f"interval_s={interval_s}: must be >= 0")
        self.iterable, self.n, self.desc, self.unit, self.disable = iterable, initial, desc, unit, disable
        self.total = total if total is not None else _len(iterable)
        self.interval_s, self.file = interval_s, file or sys.stderr
        self.postfix: dict[str, Any] = {}
        self._start_n, self._t0 = initial, time.monotonic()
        self._last = self._t0
        self._closed = False

    def __iter__(self) -> Iterator[Any]:
        for item in () if self.iterable is None else self.iterable:
            yield item
            self.update(1)
        self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self._last >= self.interval_s:
            self._last = now
            self._write(now)

    def set_postfix(self, **kwargs: Any) -> None:
        self.postfix = kwargs

    def close(self) -> None:
        """The final line (once), so a log always ends with where the loop stopped."""
        if not self._closed:
            self._closed = True
            self._write(time.monotonic())

    def line(self, now: float) -> str:
        count = f"{self.n}/{self.total}" if self.total else str(self.n)
        share = f" ({100 * self.n / self.total:.0f} %)" if self.total else ""
        rate = (self.n - self._start_n) / max(now - self._t0, 1e-9)
        post = "".join(f", {k}={v}" for k, v in self.postfix.items())
        return f"{self.desc}: {count}{share}, {rate:.2f} {self.unit}/s, {now - self._t0:.0f} s{post}"

    def _write(self, now: float) -> None:
        if not self.disable:
            print(self.line(now), file=self.file, flush=True)


def _len(iterable: Iterable[Any] | None) -> int | None:
    try:
        return len(iterable)  # type: ignore[arg-type]
    except TypeError:
        return None


def progress_bar(iterable: Iterable[Any] | None = None, *, total: int | None = None, initial: int = 0,
                 desc: str = "", unit: str = "it", disable: bool = False, file: IO[str] | None = None) -> Any:
    """A tqdm bar when `file` (default: stderr) is a terminal, else a `LineProgress` with the same calls."""
    stream = file or sys.stderr
    if _is_tty(stream):
        from tqdm import tqdm

        return tqdm(iterable, total=total, initial=initial, desc=desc, unit=unit, disable=disable, file=stream)
    return LineProgress(iterable, total=total, initial=initial, desc=desc, unit=unit, disable=disable, file=stream)


def _is_tty(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False
