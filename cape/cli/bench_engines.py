"""`cape bench engines`: its command line (the measurement: cape/bench/engines.py)."""

from __future__ import annotations

import argparse

from cape.bench.engine_backends import ENGINES
from cape.bench.engines import REFERENCE, run
from cape.cli.bench_common import add_common
from cape.dtype import TORCH_DTYPES
from cape.plan.cem import COST_SPACES, DEFAULTS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("engines", help="predictor forward and CEM plan on OpenVINO / ONNX Runtime vs eager")
    p.add_argument("--preset", default="paper", help="paper | demo | tiny (random weights)")
    p.add_argument("--horizon", type=int, default=DEFAULTS.horizon, help=f"H (default {DEFAULTS.horizon})")
    p.add_argument("--samples", type=int, default=DEFAULTS.samples, help=f"N (default {DEFAULTS.samples})")
    p.add_argument("--elites", type=int, default=DEFAULTS.elites, help=f"K (default {DEFAULTS.elites})")
    p.add_argument("--iterations", type=int, default=DEFAULTS.iterations, help=f"J (default {DEFAULTS.iterations})")
    p.add_argument("--repeats", type=int, default=5, help="timed forwards and plans per row (median)")
    p.add_argument("--dtypes", nargs="+", default=list(TORCH_DTYPES), choices=list(TORCH_DTYPES))
    p.add_argument("--engines", nargs="+", default=[e for e in ENGINES if e != REFERENCE],
                   choices=[e for e in ENGINES if e != REFERENCE], help="engines beside eager (default: all)")
    p.add_argument("--space", choices=list(COST_SPACES), default="projected", help="CEM cost space")
    add_common(p)
    p.set_defaults(func=run)
