"""Where a CEM plan's time goes (issue 25): phase wall times, and torch.profiler's op self-times by kind.

Random weights of a preset (`cape bench plan`'s models and contexts), one plan of N x J per cell:

- phases (perf_counter around the planner's pieces, no profiler): the batched forward, the cost on its
  outputs, CEM's sampling and clamping, top-k, the refit, and the rest of `plan` (checks, the final cost);
- ops (one more plan under torch.profiler): self CPU time summed by kind (matmuls, attention, norms and
  activations, elementwise, copies and dtype conversions, reductions and indexing), and what no op accounts
  for: Python and dispatch between ops. The profiler adds its own per-op cost, so small ops read high.

    PYTHONPATH=. python scripts/profile-plan.py --preset paper --dtypes bf16 fp32 --horizons 1 5 --threads 2
"""

from __future__ import annotations

import argparse
import json
import re
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile

from cape.bench.plan import problems
from cape.bench.predict import bench_model
from cape.dtype import TORCH_DTYPES
from cape.plan import cem

KINDS = [  # (kind, op-name pattern), first match wins
    ("matmul", r"addmm|^aten::mm$|bmm|linear|matmul|mkldnn|baddbmm"),
    ("attention", r"scaled_dot_product|flash_attention|softmax"),
    ("norms + activations", r"layer_norm|gelu|silu|relu|tanh|sigmoid"),
    ("copies + dtype conversions", r"_to_copy|copy_|^aten::to$|contiguous|clone|cat|stack|empty|zeros|full"),
    ("sampling (randn, clamp)", r"randn|normal|uniform|clamp"),
    ("reductions + indexing", r"topk|sort|mean|std|var|sum|norm|gather|index|select|max|min|argmax"),
    ("elementwise", r"add|mul|sub|div|neg|where|masked|pow|sqrt|rsqrt|exp|cos|sin"),
]


def kind_of(name: str) -> str:
    return next((k for k, pattern in KINDS if re.search(pattern, name)), "other ops")


def timed(store: dict[str, float], name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """fn, adding its ms to store[name]; a call on one candidate (the plan's final cost) to store[name + " 1"]."""
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        single = any(isinstance(a, torch.Tensor) and a.dim() == 4 and a.shape[1] == 1 for a in args)
        store[name + (" 1" if single else "")] += 1000 * (time.perf_counter() - t0)
        return out
    return wrapper


def phases(model: Any, ctx: Any, goal: Any, cfg: Any, repeats: int) -> dict[str, float]:
    """Median-free mean ms per plan of each phase over `repeats` plans (after one warm-up plan)."""
    cem.plan(model, ctx, goal, cfg, seeds=[0])
    store: dict[str, float] = defaultdict(float)
    saved = {n: getattr(cem, n) for n in ("cem_loop", "select_elites", "refit", "candidate_costs")}
    saved_model = {n: getattr(model, n) for n in ("predict_final", "predict")}
    try:
        cem.cem_loop = timed(store, "cem loop", saved["cem_loop"])
        cem.select_elites = timed(store, "top-k", saved["select_elites"])
        cem.refit = timed(store, "refit", saved["refit"])
        cem.candidate_costs = timed(store, "forward + cost", saved["candidate_costs"])
        for n, fn in saved_model.items():
            setattr(model, n, timed(store, "forward", fn))
        t0 = time.perf_counter()
        for r in range(repeats):
            cem.plan(model, ctx, goal, cfg, seeds=[r])
        total = 1000 * (time.perf_counter() - t0)
    finally:
        for n, fn in saved.items():
            setattr(cem, n, fn)
        for n in saved_model:
            delattr(model, n)
    per = defaultdict(float, {k: v / repeats for k, v in store.items()})
    return {"plan": total / repeats, "forward (N candidates)": per["forward"],
            "cost (N candidates)": per["forward + cost"] - per["forward"],
            "sampling + clamp": per["cem loop"] - per["forward + cost"] - per["top-k"] - per["refit"],
            "top-k": per["top-k"], "refit": per["refit"],
            "final cost (1 candidate)": per["forward + cost 1"],
            "rest of plan": total / repeats - per["cem loop"] - per["forward + cost 1"]}


def ops(model: Any, ctx: Any, goal: Any, cfg: Any) -> tuple[dict[str, float], list[tuple[str, str, float]]]:
    """Self CPU ms by kind for one profiled plan, plus the gap no op accounts for; and the top ops by shape."""
    cem.plan(model, ctx, goal, cfg, seeds=[0])
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        t0 = time.perf_counter()
        cem.plan(model, ctx, goal, cfg, seeds=[1])
        wall = 1000 * (time.perf_counter() - t0)
    by_kind: dict[str, float] = defaultdict(float)
    top = []
    for e in prof.key_averages(group_by_input_shape=True):
        ms = e.self_cpu_time_total / 1000
        by_kind[kind_of(e.key)] += ms
        top.append((e.key, str(e.input_shapes)[:90], ms))
    by_kind["Python + dispatch (no op)"] = wall - sum(by_kind.values())
    by_kind["profiled plan"] = wall
    return dict(by_kind), sorted(top, key=lambda t: -t[2])[:12]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper")
    p.add_argument("--dtypes", nargs="+", default=["bf16", "fp32"], choices=list(TORCH_DTYPES))
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 5])
    p.add_argument("--samples", type=int, default=cem.DEFAULTS.samples)
    p.add_argument("--elites", type=int, default=cem.DEFAULTS.elites)
    p.add_argument("--iterations", type=int, default=cem.DEFAULTS.iterations)
    p.add_argument("--space", default="projected")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cells = []
    for dtype in args.dtypes:
        model = bench_model(args.preset, "cpu").cast(TORCH_DTYPES[dtype])
        for h in args.horizons:
            ctx, goal = problems(model, 1, args.seed, args.space)
            cfg = cem.CEMConfig(horizon=h, samples=args.samples, elites=args.elites, iterations=args.iterations,
                                space=args.space)
            with torch.no_grad():
                cell = {"dtype": dtype, "horizon": h, "phases_ms": phases(model, ctx, goal, cfg, args.repeats)}
                cell["ops_ms"], cell["top_ops"] = ops(model, ctx, goal, cfg)
            cells.append(cell)
            _print(cell)
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)}, "cells": cells}, indent=2))


def _print(cell: dict[str, Any]) -> None:
    print(f"\n{cell['dtype']} H={cell['horizon']}")
    for k, v in cell["phases_ms"].items():
        print(f"  phase {k:28s} {v:9.1f} ms")
    for k, v in sorted(cell["ops_ms"].items(), key=lambda kv: -kv[1]):
        print(f"  ops   {k:28s} {v:9.1f} ms")
    for name, shapes, ms in cell["top_ops"]:
        print(f"  top   {name:40s} {ms:8.1f} ms  {shapes}")


if __name__ == "__main__":
    main()
