"""`cape bench ...` builds each bench's options dataclass from its parsed arguments."""

from __future__ import annotations

import pytest

from cape.bench.engines import EnginesBench
from cape.bench.plan import PlanBench
from cape.bench.predict import PredictBench
from cape.bench.serve import ServeBench
from cape.cli import build_parser, main
from cape.cli.common import options


@pytest.mark.parametrize(("bench", "cls"), [
    ("plan", PlanBench), ("predict", PredictBench), ("engines", EnginesBench), ("serve", ServeBench)])
def test_the_command_lines_defaults_are_the_dataclasses(bench, cls) -> None:
    assert options(cls, build_parser().parse_args(["bench", bench])) == cls()


def test_arguments_become_typed_options() -> None:
    args = build_parser().parse_args(["bench", "plan", "--preset", "tiny", "--horizons", "1", "3", "--threads",
                                      "auto", "--json", "out.json", "--quick"])
    opts = options(PlanBench, args)
    assert (opts.preset, opts.horizons, opts.threads, str(opts.json), opts.quick) == (
        ("tiny",), (1, 3), "auto", "out.json", True)
    serve = options(ServeBench, build_parser().parse_args(["bench", "serve", "--clients", "2,5"]))
    assert serve.clients == (2, 5)


def test_a_refused_option_is_one_line_and_exit_2(capsys) -> None:
    assert main(["bench", "predict", "--preset", "tiny", "--repeats", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["cape bench predict: error: PredictBench.repeats=0: must be an integer >= 1"]
