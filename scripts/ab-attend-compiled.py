"""Issue 25, session 24 A/B, alternating: CAPE_COMPILE's plan with the decoder's few-token self-attention traced
as broadcast products and sums (`ActionSelfAttention.attend`, what inductor now sees) against the two batched matmuls
that eager runs, both compiled with freezing.

Two copies of one random-weight model are compiled, one with its `ActionSelfAttention` modules swapped for a
subclass that keeps the matmuls under compile too; then one plan of each in turn, --rounds times, so the VM's
drifting speed slows both alike. The speed-up is the median per-round ratio (matmuls over broadcast).

    PYTHONPATH=. python scripts/ab-attend-compiled.py --cells demo:latent:bf16:5 demo:latent:fp32:5 --rounds 9
"""

from __future__ import annotations

import argparse
import statistics

import torch
from ab_common import one_plan

from cape.bench.plan import problems
from cape.bench.predict import bench_model
from cape.blocks import ActionSelfAttention, _attend_matmuls
from cape.compiled import compile_predictor
from cape.dtype import TORCH_DTYPES
from cape.plan import cem


class MatmulAttention(ActionSelfAttention):
    attend = staticmethod(_attend_matmuls)  # eager's form, even when traced


def compiled_model(preset: str, dtype: str, cfg: cem.CEMConfig, keep_matmuls: bool) -> torch.nn.Module:
    """The preset's random-weight model (seeded: both copies alike), compiled for cfg's plan and warmed."""
    model = bench_model(preset, "cpu").cast(TORCH_DTYPES[dtype]).eval()
    for m in model.modules():
        if keep_matmuls and type(m) is ActionSelfAttention:
            m.__class__ = MatmulAttention
    step = compile_predictor(model)
    step.allow(1, cfg.samples, cfg.horizon)
    with torch.no_grad():
        step.warm()
    return model


def cell(spec: str, rounds: int) -> dict[str, object]:
    preset, space, dtype, horizon = spec.split(":")
    cfg = cem.CEMConfig(horizon=int(horizon), space=space)
    arms = (("matmuls", True), ("broadcast", False))
    models = {name: compiled_model(preset, dtype, cfg, keep) for name, keep in arms}
    ctx, goal = problems(models["matmuls"], 1, 0, space)
    times: dict[str, list[float]] = {name: [] for name in models}
    plans = {name: one_plan(m, ctx, goal, cfg)[0] for name, m in models.items()}  # warm-up
    for _ in range(rounds):
        for name, m in models.items():
            times[name].append(one_plan(m, ctx, goal, cfg)[1])
    ratios = [a / b for a, b in zip(times["matmuls"], times["broadcast"], strict=True)]
    return {"cell": spec, **{f"{n}_ms": round(statistics.median(t), 1) for n, t in times.items()},
            "speedup": round(statistics.median(ratios), 3), "rounds": rounds,
            "max_action_diff": float((plans["matmuls"][0] - plans["broadcast"][0]).abs().max())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--cells", nargs="+", default=["demo:latent:bf16:5"], help="preset:space:dtype:horizon")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    for spec in args.cells:
        print(cell(spec, args.rounds), flush=True)


if __name__ == "__main__":
    main()
