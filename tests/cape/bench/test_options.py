"""The benches are libraries: typed, frozen options refused when bad, no command line in `cape/bench/`."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest

import cape.bench
from cape.bench.engines import EnginesBench
from cape.bench.plan import PlanBench
from cape.bench.predict import PredictBench
from cape.bench.serve import ServeBench

BENCH = Path(cape.bench.__file__).parent


def _argparse_uses(path: Path) -> list[str]:
    """Where `path` imports argparse or names a Namespace."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if "argparse" in names or (isinstance(node, ast.ImportFrom) and node.module == "argparse") \
                or (isinstance(node, ast.Attribute) and node.attr == "Namespace"):
            found.append(f"{path.name}:{node.lineno}")
    return found


def test_the_bench_package_has_no_argparse() -> None:
    sources = sorted(BENCH.glob("*.py"))
    assert len(sources) >= 6  # plan, predict, engines, serve, engine_backends, options
    assert [hit for path in sources for hit in _argparse_uses(path)] == []


@pytest.mark.parametrize(("options", "message"), [
    (lambda: PlanBench(repeats=0), "PlanBench.repeats=0: must be an integer >= 1"),
    (lambda: PlanBench(samples=5, elites=10), "PlanBench.samples=5: must be an integer >= elites (10)"),
    (lambda: PlanBench(horizons=()), "PlanBench.horizons=(): must be a non-empty tuple of integers >= 1"),
    (lambda: PlanBench(dtypes=("fp16",)), "PlanBench.dtypes=('fp16',): must be a non-empty tuple of"),
    (lambda: PlanBench(neighbours=-1), "PlanBench.neighbours=-1: must be an integer >= 0"),
    (lambda: PredictBench(threads=0), "PredictBench.threads=0: use 'auto' or a thread count >= 1"),
    (lambda: PredictBench(threads="2"), "PredictBench.threads='2': use 'auto', a thread count >= 1 or None"),
    (lambda: PredictBench(preset="tny"), "PredictBench.preset='tny': must be one of"),
    (lambda: EnginesBench(device="cuda"), "EnginesBench.device='cuda': must be one of ['cpu']"),
    (lambda: ServeBench(clients=(1, 0)), "ServeBench.clients=(1, 0): must be a non-empty tuple of integers >= 1"),
    (lambda: ServeBench(max_wait_ms=-1.0), "ServeBench.max_wait_ms=-1.0: must be a number >= 0"),
])
def test_a_bad_option_is_refused_with_the_value_and_the_limit(options, message) -> None:
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        options()


def test_options_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        PlanBench().repeats = 1  # type: ignore[misc]


def test_quick_makes_new_options_and_leaves_the_callers() -> None:
    asked = PlanBench(quick=True, repeats=9, naive_repeats=3, horizons=(1, 3, 5))
    run = asked.measured()
    assert (run.repeats, run.naive_repeats, run.horizons, run.naive_warmup) == (5, 1, (1, 5), 0)
    assert (asked.repeats, asked.naive_repeats, asked.horizons) == (9, 3, (1, 3, 5))
    assert run.measured() == run and PlanBench().naive_warmup == 1
    assert PredictBench(quick=True, repeats=2).measured().repeats == 5


def test_the_plan_json_records_the_same_options_as_before() -> None:
    """The keys `cape bench plan --json` wrote when its options were an argparse Namespace (and `compile`, since)."""
    assert list(PlanBench().recorded()) == [
        "preset", "horizons", "dtypes", "samples", "elites", "iterations", "repeats", "naive_repeats",
        "naive_iterations", "lockstep_preset", "lockstep_batch", "lockstep_horizons", "space", "quick",
        "neighbours", "compile", "device", "threads", "seed", "naive_warmup"]
