"""`cape bench plan`: ms per CEM plan (image encoding excluded), cached vs naive, lockstep, GFLOP/s.

Rows, all measured in one run so ratios are comparable on shared cores:

- per preset, dtype (fp32, or bf16 weights via `CapeModel.cast`, as the server's CAPE_DTYPE=bf16) and H:
  the cached plan (context and K/V once per plan) beside the naive one (`Context.uncached()`: K/V
  recomputed for every candidate). The naive plan is slow (tens of seconds), so it is timed on
  `--naive-iterations` CEM iterations and scaled by J / that count: every iteration has the same shapes
  and work, so the scaling is exact up to timing noise.
- FLOPs of one iteration counted with `FlopCounterMode` (plus CPU SDPA, which it does not count), times J;
  the achieved GFLOP/s against a matrix product of the model's dominant shape, (N*H, d) @ (d, 4d), in the
  same dtype: `x floor` = plan time / (FLOPs at the matmul rate).
- B = 8 problems in lockstep (one forward for all) vs 8 sequential plans, as throughput.
- `--neighbours K`: K busy-spinning processes run beside the whole benchmark (a robot's computer runs other
  things), so the cost of a noisy neighbour is a number in the table; each row records K and torch's threads.

The JSON's environment names the CPU model and the flags that decide bf16's speed (cape/dtype.py).

    cape bench plan --preset paper demo --repeats 5
    cape bench plan --preset demo --dtypes fp32 --neighbours 1 --threads 1
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from cape import threads
from cape.bench.predict import (
    bench_model,
    environment,
    median_ms,
    print_table,
    random_context,
    setup,
    write_json,
)
from cape.dtype import TORCH_DTYPES, CpuInfoError, read_cpu_info
from cape.model import CapeModel, Context
from cape.plan.cem import CEMConfig, candidate_costs, goal_tokens, plan

# The paper's one-decision CEM plan on an RTX 4090 (Table "Computational Efficiency of CEM Planning": N 300,
# J 15, batch size 2, image encoding excluded), ms by horizon: the row the paper preset's cells are set against.
PAPER_RTX4090_MS = {1: 335.0, 3: 340.0, 5: 356.0}
PAPER_CEM = (300, 15)  # (N, J) of those figures
SQUARE_SIZES = (2048, 4096)  # the independent floor: a plain square matmul of these sides, the faster one


# --- pieces ----------------------------------------------------------------------------------------------


def cem_config(args: argparse.Namespace, horizon: int, iterations: int | None = None) -> CEMConfig:
    """The model's weights carry the dtype, so no autocast here."""
    return CEMConfig(horizon=horizon, samples=args.samples, elites=args.elites,
                     iterations=iterations or args.iterations, space=args.space)


@torch.no_grad()
def problems(model: CapeModel, batch: int, seed: int, space: str) -> tuple[Context, torch.Tensor]:
    """`batch` random (current, goal) problems: contexts and goal tokens in the cost `space`."""
    return random_context(model, batch, seed), goal_tokens(model, random_context(model, batch, seed + 1), space)


def time_plan(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig, repeats: int,
              warmup: int = 1) -> float:
    seeds = list(range(ctx.batch))
    return median_ms(lambda: plan(model, ctx, goal, cfg, seeds=seeds), repeats, warmup)


def _cpu_sdpa_flops(query_shape: Any, key_shape: Any, value_shape: Any, *args: Any, **kwargs: Any) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


@torch.no_grad()
def iteration_flops(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig) -> int:
    """FLOPs of one CEM iteration's batched forward (the refit and sampling are negligible)."""
    cand = torch.zeros(ctx.batch, cfg.samples, cfg.horizon, model.config.action_dim, device=ctx.tokens.device)
    return count_flops(lambda: candidate_costs(model, ctx, goal, cand, cfg))


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of `fn` by FlopCounterMode, CPU attention included."""
    # FlopCounterMode has no formula for the CPU flash-attention op that SDPA dispatches to here.
    extra = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops}
    with FlopCounterMode(display=False, custom_mapping=extra) as counter:
        fn()
    return counter.get_total_flops()


def matmul_gflops(model: CapeModel, rows: int, repeats: int) -> float:
    """Rate of (rows, d) @ (d, 4d) — the MLP's shape, the model's largest matrix product — in GFLOP/s."""
    d = model.config.d_model
    return _product_gflops((rows, d, model.config.mlp_ratio * d), model.dtype, model.action_mean.device,
                           max(repeats, 10) * 4, warmup=3)


def square_matmul_gflops(dtype: torch.dtype, device: torch.device, repeats: int) -> float:
    """Rate of a plain square `a @ b` in GFLOP/s, the faster of `SQUARE_SIZES`: a floor that owes nothing to
    the model's shapes (the `x floor` column's matmul is the model's own MLP shape)."""
    return max(_product_gflops((n, n, n), dtype, device, max(repeats, 3), warmup=2) for n in SQUARE_SIZES)


def _product_gflops(shape: tuple[int, int, int], dtype: torch.dtype, device: torch.device, repeats: int,
                    warmup: int) -> float:
    """GFLOP/s of (m, k) @ (k, n) for shape (m, k, n), random operands, the median of `repeats` runs."""
    m, k, n = shape
    g = torch.Generator().manual_seed(0)
    a = torch.randn(m, k, generator=g).to(device, dtype)
    b = torch.randn(k, n, generator=g).to(device, dtype)
    ms = median_ms(lambda: a @ b, repeats, warmup=warmup)
    return 2 * m * k * n / (ms * 1e6)


# --- a noisy neighbour ---------------------------------------------------------------------------------

# One spinning core. It says when it spins (so no timing starts before it does) and exits by itself once
# orphaned: if the benchmark is killed outright (SIGKILL, no finally), a neighbour outlives it by milliseconds.
_SPINNER = ("import os\n"
            "parent = os.getppid()\n"
            "print('spinning', flush=True)\n"
            "while os.getppid() == parent:\n"
            "    for _ in range(100_000): pass\n")


@contextmanager
def neighbours(count: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """`count` busy-spinning processes for the duration of the block, killed on the way out (Ctrl-C too)."""
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for _ in range(count):
            procs.append(subprocess.Popen([sys.executable, "-c", _SPINNER], stdin=subprocess.DEVNULL,
                                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL))
        for proc in procs:
            if proc.stdout is None or proc.stdout.readline().strip() != b"spinning":
                raise RuntimeError(f"a --neighbours process exited early (code {proc.poll()})")
        yield procs
    finally:
        for proc in procs:
            proc.kill()
        for proc in procs:
            proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()


def cpu_environment() -> dict[str, Any]:
    """The CPU model and the flags that decide bf16's speed, or why they are unknown."""
    try:
        return read_cpu_info().summary()
    except CpuInfoError as exc:
        return {"cpu_model": None, "cpu_flags": None, "cpu_info_error": str(exc)}


def _conditions(args: argparse.Namespace) -> dict[str, int]:
    """What each row was measured beside: spinning neighbours and torch's intra-op threads."""
    return {"neighbours": args.neighbours, "threads": threads.describe(args.threads)}


# --- tables ----------------------------------------------------------------------------------------------


def plan_row(args: argparse.Namespace, model: CapeModel, horizon: int, dtype: str) -> dict[str, Any]:
    """One cell: cached vs naive ms per plan, FLOPs, achieved vs matmul GFLOP/s."""
    ctx, goal = problems(model, 1, args.seed, args.space)
    cfg = cem_config(args, horizon)
    cached = time_plan(model, ctx, goal, cfg, args.repeats)
    naive_cfg = cem_config(args, horizon, args.naive_iterations)
    scale = args.iterations / args.naive_iterations
    naive = scale * time_plan(model, ctx.uncached(), goal, naive_cfg, args.naive_repeats, warmup=args.naive_warmup)
    flops = args.iterations * iteration_flops(model, ctx, goal, cfg)
    rate = matmul_gflops(model, args.samples * horizon, args.repeats)
    square = square_matmul_gflops(model.dtype, model.action_mean.device, args.repeats)
    achieved = flops / (cached * 1e6)
    return {"preset": model.config.name, "dtype": dtype, "horizon": horizon, "cached_ms": cached,
            "naive_ms": naive, "naive_over_cached": naive / cached, "gflop_per_plan": flops / 1e9,
            "gflops_achieved": achieved, "gflops_matmul": rate, "x_floor": rate / achieved,
            "gflops_square": square, "x_square_floor": square / achieved,
            "x_paper_gpu": paper_ratio(args, model.config.name, horizon, cached), **_conditions(args)}


def paper_ratio(args: argparse.Namespace, preset: str, horizon: int, ms: float) -> float | None:
    """This plan's time over the paper's RTX 4090 time for the same plan (paper preset, N 300, J 15), else None."""
    same = preset == "paper" and (args.samples, args.iterations) == PAPER_CEM and horizon in PAPER_RTX4090_MS
    return ms / PAPER_RTX4090_MS[horizon] if same else None


def lockstep_row(args: argparse.Namespace, model: CapeModel, horizon: int, dtype: str) -> dict[str, Any]:
    """B problems in one lockstep plan vs the same B problems planned one after another."""
    B = args.lockstep_batch
    ctx, goal = problems(model, B, args.seed, args.space)
    cfg = cem_config(args, horizon)
    lockstep = time_plan(model, ctx, goal, cfg, args.repeats)
    singles = [(ctx.select(slice(b, b + 1)), goal[b:b + 1]) for b in range(B)]
    sequential = median_ms(lambda: [plan(model, c, g, cfg, seeds=[0]) for c, g in singles], args.repeats)
    return {"preset": model.config.name, "dtype": dtype, "horizon": horizon, "batch": B,
            "sequential_ms": sequential, "lockstep_ms": lockstep, "throughput_ratio": sequential / lockstep,
            **_conditions(args)}


def _print_plan_table(rows: Sequence[dict[str, Any]], args: argparse.Namespace) -> None:
    print_table(f"plan: N = {args.samples}, K = {args.elites}, J = {args.iterations}; ms per plan, median of "
                f"{args.repeats} (naive: {args.naive_repeats} runs of {args.naive_iterations} iteration(s) x J)",
                ["preset", "dtype", "H", "neighbours", "threads", "cached ms", "naive ms", "naive/cached", "GFLOP",
                 "GFLOP/s", "matmul GFLOP/s", "x floor", "square GFLOP/s", "x square floor", "x paper GPU"],
                [[r["preset"], r["dtype"], r["horizon"], r["neighbours"], r["threads"], r["cached_ms"], r["naive_ms"],
                  r["naive_over_cached"], r["gflop_per_plan"], r["gflops_achieved"], r["gflops_matmul"],
                  r["x_floor"], r["gflops_square"], r["x_square_floor"],
                  "" if r["x_paper_gpu"] is None else r["x_paper_gpu"]] for r in rows]
                + [["paper (RTX 4090)", "", h, "", "", ms, "", "", "", "", "", "", "", "", 1.0]
                   for h, ms in PAPER_RTX4090_MS.items() if _compared(rows, h)])


def _compared(rows: Sequence[dict[str, Any]], horizon: int) -> bool:
    return any(r["x_paper_gpu"] is not None and r["horizon"] == horizon for r in rows)


def _print_lockstep_table(rows: Sequence[dict[str, Any]], args: argparse.Namespace) -> None:
    print_table(f"lockstep: B = {args.lockstep_batch} problems in one plan vs one after another "
                f"(ms for all B, median of {args.repeats})",
                ["preset", "dtype", "H", "neighbours", "threads", "sequential ms", "lockstep ms", "throughput x"],
                [[r["preset"], r["dtype"], r["horizon"], r["neighbours"], r["threads"], r["sequential_ms"],
                  r["lockstep_ms"], r["throughput_ratio"]] for r in rows])


def _apply_quick(args: argparse.Namespace) -> None:
    args.naive_warmup = 1
    if args.quick:
        args.repeats = min(args.repeats, 5)
        args.naive_repeats, args.naive_warmup = 1, 0
        args.horizons = [h for h in args.horizons if h in (1, 5)] or args.horizons


def run(args: argparse.Namespace) -> int:
    setup(args)
    _apply_quick(args)
    with neighbours(args.neighbours):
        plan_rows, lock_rows = _measure(args)
    _print_plan_table(plan_rows, args)
    if lock_rows:
        _print_lockstep_table(lock_rows, args)
    write_json(args.json, {"environment": {**environment(), **cpu_environment()}, "options": _options(args),
                           "plan": plan_rows, "lockstep": lock_rows,
                           "paper_rtx4090_ms": {"samples": PAPER_CEM[0], "iterations": PAPER_CEM[1], "batch": 2,
                                                "ms_by_horizon": PAPER_RTX4090_MS}})
    return 0


def _measure(args: argparse.Namespace) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    plan_rows, lock_rows = [], []
    for preset in args.preset:
        for dtype in args.dtypes:
            model = bench_model(preset, args.device).cast(TORCH_DTYPES[dtype])
            plan_rows += [plan_row(args, model, h, dtype) for h in args.horizons if h <= model.config.horizon]
            if preset == args.lockstep_preset:
                lock_rows += [lockstep_row(args, model, h, dtype) for h in args.lockstep_horizons
                              if h <= model.config.horizon]
    return plan_rows, lock_rows


def _options(args: argparse.Namespace) -> dict[str, Any]:
    return {k: v for k, v in vars(args).items() if k != "func" and not k.endswith("_command")
            and k not in ("command", "json")}
