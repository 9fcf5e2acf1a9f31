"""Issue 25 lever A/B: the decoder MLP's bias + GELU fused into its GEMM (cape.fused) against eager, one process.

For each preset, dtype and horizon: the same cached-K/V CEM plan (random weights, random encoder features,
fixed seeds), planned eager and fused in alternation for `--rounds` rounds (so a noisy neighbour slows both
alike), the medians of each and the median of the per-round ratios, and the plans' agreement (the largest
|difference| of the raw actions and of the per-iteration best costs).

    python scripts/ab-fused.py --cells paper:projected:bf16:1 paper:projected:bf16:5 demo:latent:bf16:5 \
        --rounds 9 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import torch
from ab_common import finish

from cape import fused
from cape.bench.plan import problems
from cape.bench.predict import bench_model
from cape.dtype import TORCH_DTYPES
from cape.plan import cem

ONEDNN = fused._ONEDNN_BF16


def one_plan(model: Any, ctx: Any, goal: torch.Tensor, cfg: cem.CEMConfig, fuse: bool) -> tuple[Any, float]:
    """((actions, info), ms) of one plan with the fused kernel allowed or not."""
    fused._ONEDNN_BF16 = ONEDNN and fuse
    t0 = time.perf_counter()
    with torch.no_grad():
        out = cem.plan(model, ctx, goal, cfg, seeds=[0])
    return out, 1000 * (time.perf_counter() - t0)


def cell(spec: str, rounds: int) -> dict[str, Any]:
    preset, space, dtype, horizon = spec.split(":")
    model = bench_model(preset, "cpu").cast(TORCH_DTYPES[dtype])
    cfg = cem.CEMConfig(horizon=int(horizon), space=space)
    ctx, goal = problems(model, 1, 0, space)
    (eager, _), (plan, _) = one_plan(model, ctx, goal, cfg, False), one_plan(model, ctx, goal, cfg, True)  # warm
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(rounds):
        for fuse in (False, True):
            times[fuse].append(one_plan(model, ctx, goal, cfg, fuse)[1])
    ratios = [e / f for e, f in zip(times[False], times[True], strict=True)]
    return {"cell": spec, "onednn_bf16": ONEDNN,
            "eager_ms": statistics.median(times[False]), "fused_ms": statistics.median(times[True]),
            "speedup": statistics.median(ratios), "rounds": rounds,
            "max_action_diff": float((plan[0] - eager[0]).abs().max()),
            "max_best_cost_diff": float((plan[1].costs - eager[1].costs).abs().max())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", nargs="+", default=["paper:projected:bf16:1", "paper:projected:bf16:5"],
                   help="preset:space:dtype:horizon")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = [cell(c, args.rounds) for c in args.cells]
    finish(args, rows)


if __name__ == "__main__":
    main()
