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
- The same plans against a plain square matmul (`SQUARE_SIZES`, the faster side), in two ways: the plans' median
  over the rate measured before them (`x square floor`), and round by round, each plan beside one product timed
  right after it (`x sq. floor paired`: the median of those ratios, which a VM's drift moves less).
- B = 8 problems in lockstep (one forward for all) vs 8 sequential plans, as throughput.
- `--neighbours K`: K busy-spinning processes run beside the whole benchmark (a robot's computer runs other
  things), so the cost of a noisy neighbour is a number in the table; each row records K and torch's threads.

The JSON's environment names the CPU model and the flags that decide bf16's speed (cape/dtype.py).

    cape bench plan --preset paper demo --repeats 5
    cape bench plan --preset demo --dtypes fp32 --neighbours 1 --threads 1
"""

from __future__ import annotations

import math
import statistics
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from cape import threads
from cape.atomic import write_json
from cape.bench.options import BenchOptions, at_least, each_at_least, each_one_of, one_of
from cape.bench.predict import (
    HORIZONS,
    bench_model,
    environment,
    median_ms,
    print_table,
    random_context,
    setup,
)
from cape.compiled import CompiledPredictor, compile_predictor
from cape.config import PRESETS
from cape.dtype import TORCH_DTYPES, CpuInfoError, read_cpu_info
from cape.model import CapeModel, Context
from cape.plan.cem import COST_SPACES, DEFAULTS, CEMConfig, candidate_costs, goal_tokens, plan

# The paper's one-decision CEM plan on an RTX 4090 (Table "Computational Efficiency of CEM Planning": N 300,
# J 15, batch size 2, image encoding excluded), ms by horizon: the row the paper preset's cells are set against.
PAPER_RTX4090_MS = {1: 335.0, 3: 340.0, 5: 356.0}
PAPER_CEM = (300, 15)  # (N, J) of those figures
SQUARE_SIZES = (2048, 4096)  # the independent floor: a plain square matmul of these sides, the faster one
QUICK_HORIZONS = (1, 5)  # the horizons `quick` keeps
QUICK_REPEATS = 5  # the most cached repeats `quick` keeps


# --- options ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class PlanBench(BenchOptions):
    """`cape bench plan`'s options. These defaults are the command's (CEM's are `cape.plan.cem.DEFAULTS`)."""

    preset: tuple[str, ...] = ("paper", "demo")  # presets to time (random weights)
    horizons: tuple[int, ...] = HORIZONS
    dtypes: tuple[str, ...] = tuple(TORCH_DTYPES)
    samples: int = DEFAULTS.samples  # N
    elites: int = DEFAULTS.elites  # K
    iterations: int = DEFAULTS.iterations  # J
    repeats: int = 5  # timed cached plans per cell (median)
    naive_repeats: int = 3  # timed naive runs per cell (median)
    naive_iterations: int = 1  # CEM iterations per naive run (scaled to J)
    lockstep_preset: str = "demo"
    lockstep_batch: int = 8
    lockstep_horizons: tuple[int, ...] = (5,)
    space: str = "projected"  # the paper's cost space; latent skips the projection head
    quick: bool = False  # see `measured`
    neighbours: int = 0  # busy-spinning processes beside the benchmark, as a noisy neighbour
    compile: bool = False  # the cached plans through cape.compiled (CAPE_COMPILE); naive ones stay eager

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("iterations", "repeats", "naive_repeats", "naive_iterations", "lockstep_batch"):
            at_least(self, name, 1)
        at_least(self, "elites", 2)  # CEM refits a mean and a spread to its elites
        at_least(self, "samples", self.elites, "elites")  # and keeps K of its N candidates
        at_least(self, "neighbours", 0)
        each_at_least(self, "horizons", 1)
        each_at_least(self, "lockstep_horizons", 1)
        each_one_of(self, "preset", PRESETS)
        each_one_of(self, "dtypes", TORCH_DTYPES)
        one_of(self, "lockstep_preset", PRESETS)
        one_of(self, "space", COST_SPACES)

    def measured(self) -> PlanBench:
        """The options as run: `quick` keeps at most 5 cached repeats, one naive run without a warm-up and
        H = 1 and 5 (those given); a new object, so the caller's options stay what they asked for."""
        if not self.quick:
            return self
        horizons = tuple(h for h in self.horizons if h in QUICK_HORIZONS) or self.horizons
        return replace(self, repeats=min(self.repeats, QUICK_REPEATS), naive_repeats=1, horizons=horizons)

    @property
    def naive_warmup(self) -> int:
        """Untimed naive runs before the timed ones: none under `quick` (one naive run takes seconds)."""
        return 0 if self.quick else 1

    def recorded(self) -> dict[str, Any]:
        """The JSON's options, the naive warm-up included (it decides what the naive column measured)."""
        return {**super().recorded(), "naive_warmup": self.naive_warmup}


# --- pieces ----------------------------------------------------------------------------------------------


def cem_config(opts: PlanBench, horizon: int, iterations: int | None = None) -> CEMConfig:
    """The model's weights carry the dtype, so no autocast here."""
    return CEMConfig(horizon=horizon, samples=opts.samples, elites=opts.elites,
                     iterations=iterations or opts.iterations, space=opts.space)


@torch.no_grad()
def problems(model: CapeModel, batch: int, seed: int, space: str) -> tuple[Context, torch.Tensor]:
    """`batch` random (current, goal) problems: contexts and goal tokens in the cost `space`."""
    return random_context(model, batch, seed), goal_tokens(model, random_context(model, batch, seed + 1), space)


def plan_call(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig) -> Callable[[], object]:
    """One CEM plan of every problem in `ctx`, problem b seeded b: what the cells time."""
    seeds = list(range(ctx.batch))
    return lambda: plan(model, ctx, goal, cfg, seeds=seeds)


def time_plan(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig, repeats: int,
              warmup: int = 1) -> float:
    return median_ms(plan_call(model, ctx, goal, cfg), repeats, warmup)


def _cpu_sdpa_flops(query_shape: Any, key_shape: Any, value_shape: Any, *args: Any, **kwargs: Any) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def _fused_linear_flops(input_shape: Any, weight_shape: Any, *args: Any, **kwargs: Any) -> int:
    """oneDNN's linear + post-op (cape.fused): the GEMM's 2 x rows x in x out, as for addmm."""
    return 2 * math.prod(input_shape[:-1]) * weight_shape[1] * weight_shape[0]


@torch.no_grad()
def iteration_flops(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig) -> int:
    """FLOPs of one CEM iteration's batched forward (the refit and sampling are negligible)."""
    cand = torch.zeros(ctx.batch, cfg.samples, cfg.horizon, model.config.action_dim, device=ctx.tokens.device)
    return count_flops(lambda: candidate_costs(model, ctx, goal, cand, cfg))


def count_flops(fn: Callable[[], object]) -> int:
    """FLOPs of `fn` by FlopCounterMode, CPU attention included."""
    # FlopCounterMode has no formula for the CPU flash-attention op that SDPA dispatches to here, nor for the
    # fused bf16 MLP's oneDNN linear (cape.fused), which it would count as free.
    extra = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops,
             torch.ops.mkldnn._linear_pointwise: _fused_linear_flops}
    with FlopCounterMode(display=False, custom_mapping=extra) as counter:
        fn()
    return counter.get_total_flops()


def matmul_gflops(model: CapeModel, rows: int, repeats: int) -> float:
    """Rate of (rows, d) @ (d, 4d) — the MLP's shape, the model's largest matrix product — in GFLOP/s."""
    d = model.config.d_model
    return _product_gflops((rows, d, model.config.mlp_ratio * d), model.dtype, model.action_mean.device,
                           max(repeats, 10) * 4, warmup=3)


def fastest_square(dtype: torch.dtype, device: torch.device, repeats: int) -> tuple[int, float]:
    """(side, GFLOP/s) of the faster of `SQUARE_SIZES`' plain square `a @ b`: a floor that owes nothing to the
    model's shapes (the `x floor` column's matmul is the model's own MLP shape)."""
    rates = {n: _product_gflops((n, n, n), dtype, device, max(repeats, 3), warmup=2) for n in SQUARE_SIZES}
    side = max(rates, key=rates.__getitem__)
    return side, rates[side]


def _operands(shape: tuple[int, int, int], dtype: torch.dtype,
              device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (m, k) and (k, n) operands for shape (m, k, n), the same on every call."""
    m, k, n = shape
    g = torch.Generator().manual_seed(0)
    return torch.randn(m, k, generator=g).to(device, dtype), torch.randn(k, n, generator=g).to(device, dtype)


def _product_gflops(shape: tuple[int, int, int], dtype: torch.dtype, device: torch.device, repeats: int,
                    warmup: int) -> float:
    """GFLOP/s of (m, k) @ (k, n) for shape (m, k, n), random operands, the median of `repeats` runs."""
    a, b = _operands(shape, dtype, device)
    ms = median_ms(lambda: a @ b, repeats, warmup=warmup)
    return 2 * math.prod(shape) / (ms * 1e6)


def paired_plan_ms(plan_fn: Callable[[], object], side: int, dtype: torch.dtype, device: torch.device,
                   repeats: int) -> tuple[list[float], list[float]]:
    """`repeats` rounds of one plan, then one square product of `side` right after it: (plan ms, square GFLOP/s)
    by round. A shared VM's speed drifts by 2x within minutes (docs/benchmarks.md), so a ratio taken round by
    round holds where one between medians timed seconds apart does not."""
    a, b = _operands((side, side, side), dtype, device)
    plan_fn()
    a @ b  # warm-ups: the plan's first call packs weights, the product's first call allocates
    plans, rates = [], []
    for _ in range(repeats):
        plans.append(median_ms(plan_fn, 1, warmup=0))
        rates.append(2 * side**3 / (median_ms(lambda: a @ b, 1, warmup=0) * 1e6))
    return plans, rates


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


def _conditions(opts: PlanBench) -> dict[str, int | str]:
    """What each row was measured beside: spinning neighbours and torch's intra-op threads."""
    return {"neighbours": opts.neighbours, "threads": threads.describe(opts.threads)}


# --- tables ----------------------------------------------------------------------------------------------


def plan_row(opts: PlanBench, model: CapeModel, horizon: int, dtype: str,
             compiled: CompiledPredictor | None = None) -> dict[str, Any]:
    """One cell: cached vs naive ms per plan, FLOPs, achieved vs matmul GFLOP/s; with `compiled`, the cached
    plans run the compiled predictor (its compile in the untimed warm-up plan, recorded as compile_s)."""
    ctx, goal = problems(model, 1, opts.seed, opts.space)
    cfg = cem_config(opts, horizon)
    flops = opts.iterations * iteration_flops(model, ctx, goal, cfg)  # before compiling: counted eagerly
    if compiled is not None:
        compiled.allow(batch=1, samples=opts.samples, horizon=horizon)
    cached = cached_timing(opts, model, plan_call(model, ctx, goal, cfg), flops)
    naive_cfg = cem_config(opts, horizon, opts.naive_iterations)
    scale = opts.iterations / opts.naive_iterations
    naive = scale * time_plan(model, ctx.uncached(), goal, naive_cfg, opts.naive_repeats, warmup=opts.naive_warmup)
    rate = matmul_gflops(model, opts.samples * horizon, opts.repeats)
    achieved = flops / (cached["cached_ms"] * 1e6)
    return {"preset": model.config.name, "dtype": dtype, "horizon": horizon, **cached,
            "naive_ms": naive, "naive_over_cached": naive / cached["cached_ms"], "gflop_per_plan": flops / 1e9,
            "gflops_achieved": achieved, "gflops_matmul": rate, "x_floor": rate / achieved,
            "x_square_floor": cached["gflops_square"] / achieved,
            "x_paper_gpu": paper_ratio(opts, model.config.name, horizon, cached["cached_ms"]), **_conditions(opts),
            **({} if compiled is None else {"compile_s": compiled.plan_seconds(1, opts.samples, horizon)})}


def cached_timing(opts: PlanBench, model: CapeModel, plan_fn: Callable[[], object], flops: int) -> dict[str, Any]:
    """The cached plan's median ms, the square product's side and rate before it, and the plan's time over its
    floor taken round by round (`paired_plan_ms`): the median of those ratios."""
    device = model.action_mean.device
    side, square = fastest_square(model.dtype, device, opts.repeats)
    plans, rates = paired_plan_ms(plan_fn, side, model.dtype, device, opts.repeats)
    paired = statistics.median(ms * rate * 1e6 / flops for ms, rate in zip(plans, rates, strict=True))
    return {"cached_ms": statistics.median(plans), "gflops_square": square, "square_side": side,
            "x_square_floor_paired": paired}


def paper_ratio(opts: PlanBench, preset: str, horizon: int, ms: float) -> float | None:
    """This plan's time over the paper's RTX 4090 time for the same plan (paper preset, N 300, J 15), else None."""
    same = preset == "paper" and (opts.samples, opts.iterations) == PAPER_CEM and horizon in PAPER_RTX4090_MS
    return ms / PAPER_RTX4090_MS[horizon] if same else None


def lockstep_row(opts: PlanBench, model: CapeModel, horizon: int, dtype: str) -> dict[str, Any]:
    """B problems in one lockstep plan vs the same B problems planned one after another."""
    B = opts.lockstep_batch
    ctx, goal = problems(model, B, opts.seed, opts.space)
    cfg = cem_config(opts, horizon)
    lockstep = time_plan(model, ctx, goal, cfg, opts.repeats)
    singles = [(ctx.select(slice(b, b + 1)), goal[b:b + 1]) for b in range(B)]
    sequential = median_ms(lambda: [plan(model, c, g, cfg, seeds=[0]) for c, g in singles], opts.repeats)
    return {"preset": model.config.name, "dtype": dtype, "horizon": horizon, "batch": B,
            "sequential_ms": sequential, "lockstep_ms": lockstep, "throughput_ratio": sequential / lockstep,
            **_conditions(opts)}


def _print_plan_table(rows: Sequence[dict[str, Any]], opts: PlanBench) -> None:
    print_table(f"plan: N = {opts.samples}, K = {opts.elites}, J = {opts.iterations}; ms per plan, median of "
                f"{opts.repeats} (naive: {opts.naive_repeats} runs of {opts.naive_iterations} iteration(s) x J)",
                ["preset", "dtype", "H", "neighbours", "threads", "cached ms", "naive ms", "naive/cached", "GFLOP",
                 "GFLOP/s", "matmul GFLOP/s", "x floor", "square GFLOP/s", "x square floor", "x sq. floor paired",
                 "x paper GPU"],
                [[r["preset"], r["dtype"], r["horizon"], r["neighbours"], r["threads"], r["cached_ms"], r["naive_ms"],
                  r["naive_over_cached"], r["gflop_per_plan"], r["gflops_achieved"], r["gflops_matmul"],
                  r["x_floor"], r["gflops_square"], r["x_square_floor"], r["x_square_floor_paired"],
                  "" if r["x_paper_gpu"] is None else r["x_paper_gpu"]] for r in rows]
                + [["paper (RTX 4090)", "", h, "", "", ms, "", "", "", "", "", "", "", "", "", 1.0]
                   for h, ms in PAPER_RTX4090_MS.items() if _compared(rows, h)])


def _compared(rows: Sequence[dict[str, Any]], horizon: int) -> bool:
    return any(r["x_paper_gpu"] is not None and r["horizon"] == horizon for r in rows)


def _print_lockstep_table(rows: Sequence[dict[str, Any]], opts: PlanBench) -> None:
    print_table(f"lockstep: B = {opts.lockstep_batch} problems in one plan vs one after another "
                f"(ms for all B, median of {opts.repeats})",
                ["preset", "dtype", "H", "neighbours", "threads", "sequential ms", "lockstep ms", "throughput x"],
                [[r["preset"], r["dtype"], r["horizon"], r["neighbours"], r["threads"], r["sequential_ms"],
                  r["lockstep_ms"], r["throughput_ratio"]] for r in rows])


def run(opts: PlanBench) -> int:
    """Measure, print the tables, write the JSON (`opts.json`); `quick`'s cuts are applied to a copy."""
    opts = opts.measured()
    setup(opts)
    with neighbours(opts.neighbours):
        plan_rows, lock_rows = _measure(opts)
    _print_plan_table(plan_rows, opts)
    if lock_rows:
        _print_lockstep_table(lock_rows, opts)
    write_json(opts.json, {"environment": {**environment(), **cpu_environment()}, "options": opts.recorded(),
                           "plan": plan_rows, "lockstep": lock_rows,
                           "paper_rtx4090_ms": {"samples": PAPER_CEM[0], "iterations": PAPER_CEM[1], "batch": 2,
                                                "ms_by_horizon": PAPER_RTX4090_MS}})
    return 0


def _measure(opts: PlanBench) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Every preset x dtype's plan rows, and the lockstep rows of the lockstep preset (one model each)."""
    plan_rows, lock_rows = [], []
    for preset in opts.preset:
        for dtype in opts.dtypes:
            model = bench_model(preset, opts.device).cast(TORCH_DTYPES[dtype])
            compiled = compile_predictor(model.eval()) if opts.compile else None
            plan_rows += [plan_row(opts, model, h, dtype, compiled) for h in opts.horizons
                          if h <= model.config.horizon]
            if preset == opts.lockstep_preset:
                lock_rows += [lockstep_row(opts, model, h, dtype) for h in opts.lockstep_horizons
                              if h <= model.config.horizon]
    return plan_rows, lock_rows
