"""Issue 25 lever A/B: torch.compile (inductor, CPU) of the predictor's forward against eager, in one process.

For each preset, dtype and horizon: the same cached-K/V CEM plan (random weights, random encoder features,
fixed seeds) timed eager and with `model.predict_final` compiled (default mode, or `--mode max-autotune`,
optionally `--freezing`), the one-time compile cost, and the plans' agreement (the largest |difference| of
the raw actions and of the per-iteration best costs; the first iteration's elite sets equal or not).

    python scripts/ab-compile.py --preset paper --horizons 1 5 --dtypes bf16 fp32 --repeats 5 --threads 2
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import torch
from ab_common import finish

from cape.bench.plan import problems
from cape.bench.predict import bench_model, median_ms
from cape.dtype import TORCH_DTYPES
from cape.plan import cem


def compiled_copy(model: torch.nn.Module, mode: str, freezing: bool) -> Any:
    """The same model object with `predict_final` replaced by its compiled version (inductor)."""
    torch._inductor.config.freezing = freezing
    model.predict_final = torch.compile(model.predict_final, mode=None if mode == "default" else mode,
                                        dynamic=False)
    return model


def one_plan(model: Any, ctx: Any, goal: torch.Tensor, cfg: cem.CEMConfig) -> tuple[torch.Tensor, Any]:
    with torch.no_grad():
        return cem.plan(model, ctx, goal, cfg, seeds=[0])


def cell(args: argparse.Namespace, preset: str, dtype: str, horizon: int) -> dict[str, Any]:
    model = bench_model(preset, "cpu").cast(TORCH_DTYPES[dtype])
    cfg = cem.CEMConfig(horizon=horizon, samples=args.samples, elites=args.elites, iterations=args.iterations,
                        space=args.space)
    ctx, goal = problems(model, 1, 0, args.space)
    eager_ms = median_ms(lambda: one_plan(model, ctx, goal, cfg), args.repeats)
    eager_actions, eager_info = one_plan(model, ctx, goal, cfg)
    t0 = time.perf_counter()
    compiled_copy(model, args.mode, args.freezing)
    actions, info = one_plan(model, ctx, goal, cfg)  # the first call compiles (N candidates, then the final 1)
    compile_s = time.perf_counter() - t0
    ms = median_ms(lambda: one_plan(model, ctx, goal, cfg), args.repeats)
    return {"preset": preset, "dtype": dtype, "horizon": horizon, "eager_ms": eager_ms, "compiled_ms": ms,
            "speedup": eager_ms / ms, "compile_s": compile_s,
            "max_action_diff": float((actions - eager_actions).abs().max()),
            "max_best_cost_diff": float((info.costs - eager_info.costs).abs().max())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", nargs="+", default=["paper"])
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 5])
    p.add_argument("--dtypes", nargs="+", default=["bf16", "fp32"], choices=list(TORCH_DTYPES))
    p.add_argument("--samples", type=int, default=cem.DEFAULTS.samples)
    p.add_argument("--elites", type=int, default=cem.DEFAULTS.elites)
    p.add_argument("--iterations", type=int, default=cem.DEFAULTS.iterations)
    p.add_argument("--space", default="projected")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--mode", default="default", choices=["default", "max-autotune", "reduce-overhead"])
    p.add_argument("--freezing", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = [cell(args, pr, d, h) for pr in args.preset for d in args.dtypes for h in args.horizons]
    finish(args, rows)


if __name__ == "__main__":
    main()
