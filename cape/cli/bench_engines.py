"""`cape bench engines`: its command line (the measurement and its options: cape/bench/engines.py)."""

from __future__ import annotations

import argparse

from cape.bench.engines import BESIDE, EnginesBench, run
from cape.cli.bench_common import add_common, command
from cape.dtype import TORCH_DTYPES
from cape.plan.cem import COST_SPACES

D = EnginesBench()  # the defaults, written once (in the dataclass)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("engines", help="predictor forward and CEM plan on OpenVINO / ONNX Runtime vs eager")
    p.add_argument("--preset", default=D.preset, help="paper | demo | tiny (random weights)")
    p.add_argument("--horizon", type=int, default=D.horizon, help=f"H (default {D.horizon})")
    p.add_argument("--samples", type=int, default=D.samples, help=f"N (default {D.samples})")
    p.add_argument("--elites", type=int, default=D.elites, help=f"K (default {D.elites})")
    p.add_argument("--iterations", type=int, default=D.iterations, help=f"J (default {D.iterations})")
    p.add_argument("--repeats", type=int, default=D.repeats, help="timed forwards and plans per row (median)")
    p.add_argument("--dtypes", nargs="+", default=D.dtypes, choices=list(TORCH_DTYPES))
    p.add_argument("--engines", nargs="+", default=D.engines, choices=list(BESIDE),
                   help="engines beside eager (default: all)")
    p.add_argument("--space", choices=list(COST_SPACES), default=D.space, help="CEM cost space")
    add_common(p)
    p.set_defaults(func=command(EnginesBench, run))
