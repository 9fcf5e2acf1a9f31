"""`cape bench predict | plan | serve | engines`: speed tables (medians of several runs, ratios within one run).

The measurements are the library's (`cape/bench/`); the command lines are here (`bench_*.py`)."""

from __future__ import annotations

import argparse

from cape.cli.bench_engines import register as engines
from cape.cli.bench_plan import register as plan
from cape.cli.bench_predict import register as predict
from cape.cli.bench_serve import register as serve

BENCHES = (predict, plan, serve, engines)  # each adds its sub-command


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks that print tables")
    bsub = p.add_subparsers(dest="bench_command", required=True, metavar="BENCH")
    for add in BENCHES:
        add(bsub)
