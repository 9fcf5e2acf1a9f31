"""Issue 25: can two cores share one CEM iteration's forward better than oneDNN's and ATen's two intra-op threads?

One iteration's batched forward (`candidate_costs` on N candidates; random weights of a preset, cached K/V, the
cost space given) is timed, one arm after the other in each round, so the VM's drift slows every arm alike:

- `threads`: the whole batch at --threads intra-op threads (what a plan does);
- `chunks C`: the batch in C chunks one after the other, same threads (smaller working sets, more calls);
- `python threads`: two Python threads, one half each, one intra-op thread each (the ops release the GIL);
- `processes`: two worker processes, one half each, one thread each, candidates and costs over pipes;
- `fixed cost`: the same forward on one candidate: what a forward costs whatever its size.

It prints each arm's median ms and whether its costs equal the whole batch's bit for bit, and how many ATen ops
one forward dispatches.

    PYTHONPATH=. python scripts/split-forward.py --cell demo:latent:bf16:5 --rounds 15 --threads 2
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from cape.bench.plan import problems
from cape.bench.predict import bench_model
from cape.dtype import TORCH_DTYPES
from cape.plan import cem
from cape.plan.costs import candidate_costs

CHUNKS = (2, 3, 6)


def build(cell: str) -> tuple[Callable[[torch.Tensor], torch.Tensor], int]:
    """`preset:space:dtype:horizon` -> (candidates (1, n, H, A) -> costs (1, n), A); seed 0 weights and problem."""
    preset, space, dtype, horizon = cell.split(":")
    torch.manual_seed(0)
    model = bench_model(preset, "cpu").cast(TORCH_DTYPES[dtype])
    ctx, goal = problems(model, 1, 0, space)
    cfg = cem.CEMConfig(horizon=int(horizon), space=space)
    return lambda cand: candidate_costs(model, ctx, goal, cand, cfg), model.config.action_dim


def worker(cell: str, conn: Any) -> None:
    """A process that costs the halves it is sent, on one thread, until it is sent None."""
    torch.set_num_threads(1)
    costs, _ = build(cell)
    with torch.no_grad():
        while (cand := conn.recv()) is not None:
            conn.send(costs(cand))


def arms(cell: str, samples: int, threads: int) -> tuple[dict[str, Callable[[], torch.Tensor]], Callable[[], None]]:
    """Each arm's call (costs of the same candidates), and what closes the workers."""
    costs, action_dim = build(cell)
    horizon = int(cell.split(":")[3])
    cand = torch.rand(1, samples, horizon, action_dim, generator=torch.Generator().manual_seed(1)) * 2 - 1
    halves = cand.chunk(2, dim=1)
    pool = ThreadPoolExecutor(2)
    pipes = [_start(cell) for _ in halves]

    def at(n: int, fn: Callable[[], torch.Tensor]) -> Callable[[], torch.Tensor]:
        def call() -> torch.Tensor:
            torch.set_num_threads(n)
            return fn()
        return call

    def one_thread_half(half: torch.Tensor) -> torch.Tensor:
        torch.set_num_threads(1)
        return costs(half)

    def processes() -> torch.Tensor:
        for conn, half in zip(pipes, halves, strict=True):
            conn.send(half)
        return torch.cat([conn.recv() for conn in pipes], 1)

    table = {"threads": at(threads, lambda: costs(cand))}
    table |= {f"chunks {c}": at(threads, lambda c=c: torch.cat([costs(x) for x in cand.chunk(c, 1)], 1))
              for c in CHUNKS}
    table["python threads"] = lambda: torch.cat(list(pool.map(one_thread_half, halves)), 1)
    table["processes"] = processes
    table["fixed cost"] = at(threads, lambda: costs(cand[:, :1]))
    def close() -> None:
        for conn in pipes:
            conn.send(None)

    return table, close


def _start(cell: str) -> Any:
    ours, theirs = mp.Pipe()
    mp.get_context("spawn").Process(target=worker, args=(cell, theirs), daemon=True).start()
    return ours


class _OpCount(TorchDispatchMode):
    """Counts the ATen ops dispatched inside it."""

    ops = 0

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        self.ops += 1
        return func(*args, **(kwargs or {}))


def ops_per_forward(fn: Callable[[], torch.Tensor]) -> int:
    with torch.no_grad(), _OpCount() as counter:
        fn()
    return counter.ops


def measure(table: dict[str, Callable[[], torch.Tensor]], rounds: int) -> dict[str, Any]:
    """Median ms of each arm over `rounds` rounds (one warm-up), and whether its costs equal `threads`'s."""
    with torch.no_grad():
        outputs = {name: fn() for name, fn in table.items()}
        times: dict[str, list[float]] = {name: [] for name in table}
        for _ in range(rounds):
            for name, fn in table.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(1000 * (time.perf_counter() - t0))
    whole = outputs["threads"]
    return {name: {"ms": statistics.median(ms),
                   "equal": None if name == "fixed cost" else torch.equal(outputs[name], whole)}
            for name, ms in times.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--cell", default="demo:latent:bf16:5", help="preset:space:dtype:horizon")
    p.add_argument("--samples", type=int, default=cem.DEFAULTS.samples)
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    table, close = arms(args.cell, args.samples, args.threads)
    rows = measure(table, args.rounds)
    ops = ops_per_forward(table["threads"])
    close()
    for name, row in rows.items():
        print(f"{name:16s} {row['ms']:8.2f} ms   equal to the whole batch: {row['equal']}")
    print(f"ATen ops in one forward: {ops}")
    print(json.dumps({"options": vars(args), "rows": rows, "ops_per_forward": ops}))


if __name__ == "__main__":
    main()
