"""Issue 25 lever 3 A/B: every bf16 linear through oneDNN with its weight packed once (cape.fused), against
lever 2 alone (only the decoder MLP's first layer fused, its weight re-laid out per call), in one process.

"Lever 2" here re-creates the code before lever 3: `nn.Linear`s run `F.linear`, the MLP's first layer runs
`_linear_pointwise` on the plain weight, and the projection and state heads apply GELU on their own. Each cell
plans the same cached-K/V CEM problem (random weights and features, fixed seeds) both ways in alternation for
`--rounds` rounds, and reports the medians, the median per-round ratio and the plans' agreement.

    python scripts/ab-packed.py --cells paper:projected:bf16:1 paper:projected:bf16:5 demo:latent:bf16:5 \
        --rounds 9 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from ab_common import finish
from torch import nn

from cape import fused
from cape.bench.plan import problems
from cape.bench.predict import bench_model
from cape.dtype import TORCH_DTYPES
from cape.plan import cem

LEVER3 = fused.linear, fused.linear_gelu, fused.GeluMLP.forward


def lever2_linear(x: torch.Tensor, layer: nn.Linear, rows: slice | None = None) -> torch.Tensor:
    w, b = (layer.weight, layer.bias) if rows is None else (layer.weight[rows], layer.bias[rows])
    return F.linear(x, w, b)


def lever2_gelu(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    if fused.fusable(x, layer):  # the decoder MLP's first layer (GeluMLP's heads below do not come here)
        return torch.ops.mkldnn._linear_pointwise(x, layer.weight, layer.bias, "gelu", [], "none")
    return F.gelu(layer(x))


def lever2_head(self: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    return F.linear(F.gelu(F.linear(x, self[0].weight, self[0].bias)), self[2].weight, self[2].bias)


def use(lever3: bool) -> None:
    fused.linear, fused.linear_gelu, fused.GeluMLP.forward = LEVER3 if lever3 else (lever2_linear, lever2_gelu,
                                                                                    lever2_head)


def one_plan(model: Any, ctx: Any, goal: torch.Tensor, cfg: cem.CEMConfig, lever3: bool) -> tuple[Any, float]:
    use(lever3)
    t0 = time.perf_counter()
    with torch.no_grad():
        out = cem.plan(model, ctx, goal, cfg, seeds=[0])
    return out, 1000 * (time.perf_counter() - t0)


def cell(spec: str, rounds: int) -> dict[str, Any]:
    preset, space, dtype, horizon = spec.split(":")
    model = bench_model(preset, "cpu").cast(TORCH_DTYPES[dtype])
    cfg = cem.CEMConfig(horizon=int(horizon), space=space)
    ctx, goal = problems(model, 1, 0, space)
    (old, _), (new, _) = one_plan(model, ctx, goal, cfg, False), one_plan(model, ctx, goal, cfg, True)  # warm
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(rounds):
        for lever3 in (False, True):
            times[lever3].append(one_plan(model, ctx, goal, cfg, lever3)[1])
    ratios = [a / b for a, b in zip(times[False], times[True], strict=True)]
    return {"cell": spec, "onednn_bf16": fused.available(),
            "lever2_ms": statistics.median(times[False]), "lever3_ms": statistics.median(times[True]),
            "speedup": statistics.median(ratios), "rounds": rounds,
            "max_action_diff": float((new[0] - old[0]).abs().max()),
            "max_best_cost_diff": float((new[1].costs - old[1].costs).abs().max())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", nargs="+", default=["paper:projected:bf16:1", "paper:projected:bf16:5"],
                   help="preset:space:dtype:horizon")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    finish(args, [cell(c, args.rounds) for c in args.cells])


if __name__ == "__main__":
    main()
