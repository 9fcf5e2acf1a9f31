"""`cape bench serve`: its command line (the measurement and its options: cape/bench/serve.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cape.bench.serve import PRESETS, ServeBench, run
from cape.cli.bench_common import command

D = ServeBench()  # the defaults, written once (in the dataclass)


def counts(text: str) -> tuple[int, ...]:
    """argparse type of --clients: comma-separated integers (that each is >= 1 ServeBench checks)."""
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: need comma-separated integers, e.g. 1,4,8") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="HTTP /v1/plan latency and plans/s, batching on and off")
    p.add_argument("--checkpoint", default=D.checkpoint, help="default: the bundled demo checkpoint")
    p.add_argument("--preset", choices=PRESETS, default=D.preset,
                   help="benchmark random weights of this preset instead of a checkpoint file")
    p.add_argument("--samples", type=int, default=D.samples)
    p.add_argument("--iterations", type=int, default=D.iterations)
    p.add_argument("--elites", type=int, default=D.elites)
    p.add_argument("--horizon", type=int, default=D.horizon, help="clamped to the model's max horizon")
    p.add_argument("--requests", type=int, default=D.requests, help="requests per client")
    p.add_argument("--clients", type=counts, default=D.clients, help="comma-separated concurrent client counts")
    p.add_argument("--max-batch", type=int, default=D.max_batch, help="the server's max_batch with batching on")
    p.add_argument("--max-wait-ms", type=float, default=D.max_wait_ms)
    p.add_argument("--threads", type=int, default=D.threads, help="torch threads, server and in-process alike")
    p.add_argument("--image-size", type=int, default=D.image_size)
    p.add_argument("--json", type=Path, default=D.json, help="also write the results to this JSON file")
    p.set_defaults(func=command(ServeBench, run))
