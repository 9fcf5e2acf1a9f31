"""Progress bars: tqdm on a terminal; plain lines, one per interval, in a file or a pipe."""

from __future__ import annotations

import io

import pytest
from tqdm import tqdm

from cape.progress import LineProgress, progress_bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_tqdm_and_a_file_gets_lines() -> None:
    assert isinstance(progress_bar(total=3, file=Terminal()), tqdm)
    assert isinstance(progress_bar(total=3, file=io.StringIO()), LineProgress)


def test_lines_one_per_interval_without_carriage_returns() -> None:
    out = io.StringIO()
    bar = LineProgress(total=4, desc="train", unit="step", interval_s=0.0, file=out)
    for i in range(4):
        bar.set_postfix(loss=f"{1.0 / (i + 1):.3f}")
        bar.update(1)
    bar.close()
    bar.close()  # once only
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 5  # one per update and the final one
    assert lines[0].startswith("train: 1/4 (25 %), ") and lines[0].endswith("loss=1.000")
    assert lines[-1].startswith("train: 4/4 (100 %), ") and "step/s" in lines[-1] and lines[-1].endswith("loss=0.250")


def test_a_long_interval_prints_only_the_final_line_and_iteration_counts() -> None:
    out = io.StringIO()
    items = list(progress_bar(iter(range(7)), total=7, desc="episodes", unit="ep", file=out))
    assert items == list(range(7))
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("episodes: 7/7 (100 %), ") and " ep/s, " in lines[0]


def test_unknown_total_initial_and_disable() -> None:
    out = io.StringIO()
    with LineProgress(iter("ab"), desc="x", initial=5, file=out) as bar:
        list(bar)
    assert out.getvalue().startswith("x: 7, ")  # no total: the count alone
    quiet = io.StringIO()
    LineProgress(total=2, disable=True, interval_s=0.0, file=quiet).update(2)
    assert quiet.getvalue() == ""
    with pytest.raises(ValueError, match="interval_s"):
        LineProgress(interval_s=-1.0)
