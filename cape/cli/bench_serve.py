"""`cape bench serve`: its command line (the measurement: cape/bench/serve.py)."""

from __future__ import annotations

import argparse

from cape.bench.serve import run
from cape.plan.cem import DEFAULTS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="HTTP /v1/plan latency and plans/s, batching on and off")
    p.add_argument("--checkpoint", default=None, help="default: the bundled demo checkpoint")
    p.add_argument("--preset", choices=("tiny", "demo"), default=None,
                   help="benchmark random weights of this preset instead of a checkpoint file")
    p.add_argument("--samples", type=int, default=DEFAULTS.samples)
    p.add_argument("--iterations", type=int, default=DEFAULTS.iterations)
    p.add_argument("--elites", type=int, default=DEFAULTS.elites)
    p.add_argument("--horizon", type=int, default=DEFAULTS.horizon, help="clamped to the model's max horizon")
    p.add_argument("--requests", type=int, default=10, help="requests per client")
    p.add_argument("--clients", default="1,4,8", help="comma-separated concurrent client counts")
    p.add_argument("--max-batch", type=int, default=8, help="the server's max_batch with batching on")
    p.add_argument("--max-wait-ms", type=float, default=5.0)
    p.add_argument("--threads", type=int, default=None, help="torch threads, server and in-process alike")
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    p.set_defaults(func=run)
