"""`cape bench plan`: its command line (the measurement and its options: cape/bench/plan.py)."""

from __future__ import annotations

import argparse

from cape.bench.plan import PlanBench, run
from cape.cli.bench_common import add_common, command, non_negative
from cape.dtype import TORCH_DTYPES
from cape.plan.cem import COST_SPACES

D = PlanBench()  # the defaults, written once (in the dataclass)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="ms per CEM plan: cached vs naive, lockstep vs sequential, GFLOP/s")
    p.add_argument("--preset", nargs="+", default=D.preset, help="presets to time (random weights)")
    p.add_argument("--horizons", type=int, nargs="+", default=D.horizons)
    p.add_argument("--dtypes", nargs="+", default=D.dtypes, choices=list(TORCH_DTYPES))
    p.add_argument("--samples", type=int, default=D.samples, help="N")
    p.add_argument("--elites", type=int, default=D.elites, help="K")
    p.add_argument("--iterations", type=int, default=D.iterations, help="J")
    p.add_argument("--repeats", type=int, default=D.repeats, help="timed cached plans per cell (median)")
    p.add_argument("--naive-repeats", type=int, default=D.naive_repeats, help="timed naive runs per cell (median)")
    p.add_argument("--naive-iterations", type=int, default=D.naive_iterations,
                   help="CEM iterations per naive run (scaled to J)")
    p.add_argument("--lockstep-preset", default=D.lockstep_preset)
    p.add_argument("--lockstep-batch", type=int, default=D.lockstep_batch)
    p.add_argument("--lockstep-horizons", type=int, nargs="+", default=D.lockstep_horizons)
    p.add_argument("--space", choices=list(COST_SPACES), default=D.space,
                   help="CEM cost space (the paper's projected one by default; latent skips the projection head)")
    p.add_argument("--quick", action="store_true", help="5 cached repeats, 1 naive run, H = 1 and 5 only")
    p.add_argument("--neighbours", type=non_negative, default=D.neighbours, metavar="K",
                   help="K busy-spinning processes beside the benchmark, as a noisy neighbour (default 0)")
    p.add_argument("--compile", action="store_true",
                   help="cached plans with the predictor compiled by inductor (CAPE_COMPILE; cape/compiled.py): "
                        "each cell's compile is untimed and recorded as compile_s")
    add_common(p)
    p.set_defaults(func=command(PlanBench, run))
