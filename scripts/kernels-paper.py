"""Issue 25: the paper-scale plan's kernels timed alone, in one process, against the plan's square-matmul floor.

- the cross-attention over the image's 257 keys (8 heads, head dim 48) at H = 1 (300 queries) and H = 5 (1,500):
  the CPU flash kernel SDPA dispatches to, against the explicit `q @ kᵀ`, softmax, `@ v` and `baddbmm` forms;
- the kernel's time for one plan (N 300, J 15: 15 iterations x 6 decoder layers) against that plan's whole
  floor (its FLOPs at the square bf16 matmul rate measured here);
- a decoder MLP's first layer, 1,500 rows, at the demo's and the paper's widths: oneDNN's packed GEMM alone,
  with its exact-erf GELU post-op, and with a separate `F.gelu`.

Each arm is timed in alternation with the others of its row, medians of `--rounds`.

    PYTHONPATH=. python scripts/kernels-paper.py --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from cape.bench.plan import fastest_square

PAPER_GFLOP = {1: 120.4, 5: 560.4}  # one plan's FLOPs (`cape bench plan`'s GFLOP column)
CALLS_PER_PLAN = 15 * 6  # CEM iterations x decoder layers


def medians(arms: dict[str, Callable[[], object]], rounds: int, calls: int = 10) -> dict[str, float]:
    """ms per call of each arm, timed in alternation."""
    times: dict[str, list[float]] = {k: [] for k in arms}
    for f in arms.values():
        f()
    for _ in range(rounds):
        for k, f in arms.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                f()
            times[k].append(1000 * (time.perf_counter() - t0) / calls)
    return {k: statistics.median(v) for k, v in times.items()}


def attention(queries: int, rounds: int) -> dict[str, float]:
    h, keys, hd, dt = 8, 257, 48, torch.bfloat16
    q, k, v = (torch.randn(1, h, n, hd).to(dt) for n in (queries, keys, keys))
    q3, k3, v3 = q[0], k[0], v[0]
    out = torch.empty(h, queries, keys, dtype=dt)
    return medians({
        "sdpa": lambda: F.scaled_dot_product_attention(q, k, v),
        "explicit": lambda: ((q * hd ** -0.5) @ k.transpose(-1, -2)).softmax(-1) @ v,
        "baddbmm": lambda: torch.bmm(torch.baddbmm(out, q3, k3.transpose(1, 2), beta=0, alpha=hd ** -0.5)
                                     .softmax(-1), v3),
    }, rounds)


def mlp_first_layer(d: int, rounds: int) -> dict[str, float]:
    ops = torch.ops.mkldnn
    x, w, b = torch.randn(1500, d).bfloat16(), (torch.randn(4 * d, d) * 0.1).bfloat16(), torch.randn(4 * d).bfloat16()
    pw = ops._reorder_linear_weight(w)
    return medians({
        "gemm": lambda: ops._linear_pointwise(x, pw, b, "none", [], ""),
        "gemm+gelu post-op": lambda: ops._linear_pointwise(x, pw, b, "gelu", [], "none"),
        "gemm, then F.gelu": lambda: F.gelu(ops._linear_pointwise(x, pw, b, "none", [], "")),
    }, rounds)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=15)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    _, rate = fastest_square(torch.bfloat16, torch.device("cpu"), 5)
    print(f"square bf16 matmul: {rate:.0f} GFLOP/s")
    for horizon, queries in ((1, 300), (5, 1500)):
        ms = attention(queries, args.rounds)
        floor = PAPER_GFLOP[horizon] / rate * 1000
        print(f"H = {horizon}, {queries} queries: " + ", ".join(f"{k} {v:.3f} ms" for k, v in ms.items())
              + f"; sdpa x {CALLS_PER_PLAN} = {ms['sdpa'] * CALLS_PER_PLAN:.0f} ms a plan, the plan's floor"
              f" {floor:.0f} ms")
    for d in (128, 384):
        ms = mlp_first_layer(d, args.rounds)
        print(f"1500 x {d} @ {d} x {4 * d}: " + ", ".join(f"{k} {v:.3f} ms" for k, v in ms.items()))


if __name__ == "__main__":
    main()
