"""`cape bench predict`: its command line (the measurement and its options: cape/bench/predict.py)."""

from __future__ import annotations

import argparse

from cape.bench.predict import PredictBench, run
from cape.cli.bench_common import add_common, command

D = PredictBench()  # the defaults, written once (in the dataclass)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="ms per batched predict, cached K/V vs plain context")
    p.add_argument("--preset", default=D.preset, help="paper | demo | tiny (random weights)")
    p.add_argument("--samples", type=int, default=D.samples, help="N sequences per predict")
    p.add_argument("--horizons", type=int, nargs="+", default=D.horizons)
    p.add_argument("--repeats", type=int, default=D.repeats, help="timed runs per cell (the median is reported)")
    p.add_argument("--quick", action="store_true", help="5 repeats")
    add_common(p)
    p.set_defaults(func=command(PredictBench, run))
