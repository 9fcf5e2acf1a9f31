"""`cape bench predict | plan | serve | engines`: speed tables (medians of several runs, ratios within one run)."""

from __future__ import annotations

import argparse
import importlib

BENCHES = {"predict": "cape.bench.predict", "plan": "cape.bench.plan", "serve": "cape.bench.serve",
           "engines": "cape.bench.engines"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks that print tables")
    bsub = p.add_subparsers(dest="bench_command", required=True, metavar="BENCH")
    for module in BENCHES.values():
        importlib.import_module(module).register(bsub)
