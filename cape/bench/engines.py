"""`cape bench engines`: the CEM's per-iteration forward on CPU inference engines vs eager PyTorch.

For one preset (random weights) and horizon, each engine of cape/bench/engine_backends.py is built for the
same context and timed in the same process and thread count as eager, per dtype:

- fwd ms: one `predict_final` of N candidates against the cached K/V (median of --repeats);
- plan ms: a full CEM plan (`cape.plan.cem.plan` with a cost function whose forward is the engine's, so
  sampling, the projection head, the cost and the refit are the same code for every row);
- engine/eager: time ratios against eager of the same dtype (< 1: the engine is faster);
- agreement with eager of the same dtype, on a fixed seed: whether the first iteration's elites (the same
  candidates for both) are the same set, the largest |difference| of the final plan (raw units) and of the
  per-iteration best costs, and the largest |difference| of the predicted latents on those candidates
  (also against fp32 eager, which shows the size of bf16's own rounding).

An engine that fails to build or run gets a row with its error (the JSON keeps the whole message).

    cape bench engines --preset paper --horizon 5 --threads 1 --repeats 5 --json engines.json
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from cape.atomic import write_json
from cape.bench.engine_backends import ENGINES, EngineTarget, Forward
from cape.bench.options import BenchOptions, at_least, each_one_of, one_of
from cape.bench.plan import cpu_environment
from cape.bench.predict import (
    bench_model,
    environment,
    median_ms,
    print_table,
    random_context,
    setup,
)
from cape.config import PRESETS
from cape.dtype import TORCH_DTYPES
from cape.extras import EXTRAS
from cape.model import CapeModel
from cape.plan.cem import (
    COST_SPACES,
    DEFAULTS,
    CEMConfig,
    CostFn,
    PlanInfo,
    goal_tokens,
    plan,
    space_distance,
    state_tokens,
)

__all__ = ["BESIDE", "REFERENCE", "EnginesBench", "engine_costs", "run"]

REFERENCE = "eager"
BESIDE = tuple(e for e in ENGINES if e != REFERENCE)  # the engines measured against the reference


@dataclass(frozen=True, kw_only=True)
class EnginesBench(BenchOptions):
    """`cape bench engines`'s options. These defaults are the command's (CEM's are `cape.plan.cem.DEFAULTS`)."""

    preset: str = "paper"  # random weights of this preset
    horizon: int = DEFAULTS.horizon  # H
    samples: int = DEFAULTS.samples  # N
    elites: int = DEFAULTS.elites  # K
    iterations: int = DEFAULTS.iterations  # J
    repeats: int = 5  # timed forwards and plans per row (median)
    dtypes: tuple[str, ...] = tuple(TORCH_DTYPES)
    engines: tuple[str, ...] = BESIDE  # engines beside eager
    space: str = "projected"  # CEM cost space

    def __post_init__(self) -> None:
        super().__post_init__()
        one_of(self, "device", ("cpu",))  # it measures CPU inference engines
        one_of(self, "preset", PRESETS)
        for name in ("horizon", "iterations", "repeats"):
            at_least(self, name, 1)
        at_least(self, "elites", 2)  # CEM refits a mean and a spread to its elites
        at_least(self, "samples", self.elites, "elites")  # and keeps K of its N candidates
        each_one_of(self, "dtypes", TORCH_DTYPES)
        each_one_of(self, "engines", BESIDE)
        one_of(self, "space", COST_SPACES)


def engine_costs(forward: Forward, model: CapeModel, goal: torch.Tensor, space: str) -> CostFn:
    """The CEM cost of `cape.plan.cem.candidate_costs` (final step, no autocast) around any forward."""
    g = goal.float()[:, None]

    def costs(cand: torch.Tensor) -> torch.Tensor:
        u = state_tokens(model, forward(cand).to(model.dtype), space).float()
        return space_distance(model, u, g, space)

    return costs


# --- one dtype: the problem every engine of it is measured on --------------------------------------------


@dataclass(frozen=True)
class Problem:
    """One dtype's model, context, goal, CEM config and first-iteration candidates; eager's results on it."""

    target: EngineTarget
    goal: torch.Tensor
    cfg: CEMConfig
    cand: torch.Tensor  # (1, N, H, A): CEM's first candidates for seed 0 (mu 0, sigma 1, no bounds)
    z_fp32: torch.Tensor  # fp32 eager's latents on `cand`

    def __post_init__(self) -> None:
        if self.cand.shape[1] != self.cfg.samples or self.cand.shape[2] != self.cfg.horizon:
            raise ValueError(f"Problem.cand {tuple(self.cand.shape)} does not match N = {self.cfg.samples}, "
                             f"H = {self.cfg.horizon}")

    def costs(self, forward: Forward) -> CostFn:
        return engine_costs(forward, self.target.model, self.goal, self.cfg.space)

    def plan(self, forward: Forward) -> PlanInfo:
        return plan(self.target.model, self.target.ctx, self.goal, self.cfg, seeds=[0],
                    cost_fn=self.costs(forward))[1]


@torch.no_grad()
def problem(opts: EnginesBench, fp32: CapeModel, dtype: str) -> Problem:
    """`dtype`'s problem, from the same seeds for every dtype, so rows of different dtypes compare."""
    model = fp32 if dtype == "fp32" else copy.deepcopy(fp32).cast(TORCH_DTYPES[dtype])
    cfg = CEMConfig(horizon=opts.horizon, samples=opts.samples, elites=opts.elites, iterations=opts.iterations,
                    space=opts.space)
    ctx = random_context(model, 1, opts.seed)
    goal = goal_tokens(model, random_context(model, 1, opts.seed + 1), opts.space)
    noise = torch.randn(opts.samples, opts.horizon, model.config.action_dim,
                        generator=torch.Generator().manual_seed(0))
    cand = noise[None]  # cem_loop's first candidates for seeds=[0]: 0 + 1 * noise, unclipped
    z_fp32 = fp32.predict_final(random_context(fp32, 1, opts.seed), cand).float()
    target = EngineTarget(fp32, model, ctx, opts.horizon, dtype, torch.get_num_threads())
    return Problem(target, goal, cfg, cand, z_fp32)


# --- rows ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Measured:
    """One engine's results on a Problem (eager's are the reference for its dtype)."""

    build_s: float
    fwd_ms: float
    plan_ms: float
    z: torch.Tensor
    info: PlanInfo
    elites: frozenset[int]


@torch.no_grad()
def measure(name: str, prob: Problem, repeats: int) -> Measured:
    """Build (with warm-up calls at N and at 1, which compile the lazy engines), then time."""
    t0 = time.perf_counter()
    forward = ENGINES[name](prob.target)
    z = forward(prob.cand).float()
    forward(prob.cand[:, :1])
    build_s = time.perf_counter() - t0
    fwd_ms = median_ms(lambda: forward(prob.cand), repeats)
    info = prob.plan(forward)  # also the plans' warm-up
    plan_ms = median_ms(lambda: prob.plan(forward), repeats, warmup=0)
    top = prob.costs(forward)(prob.cand).topk(prob.cfg.elites, dim=1, largest=False).indices[0]
    return Measured(build_s, fwd_ms, plan_ms, z, info, frozenset(top.tolist()))


def max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).abs().max())


def row(name: str, prob: Problem, got: Measured, ref: Measured) -> dict[str, Any]:
    return {"engine": name, "dtype": prob.target.dtype, "threads": prob.target.threads, "status": "ok",
            "build_s": got.build_s, "fwd_ms": got.fwd_ms, "fwd_ratio": got.fwd_ms / ref.fwd_ms,
            "plan_ms": got.plan_ms, "plan_ratio": got.plan_ms / ref.plan_ms, "same_elites": got.elites == ref.elites,
            "plan_equal": bool(torch.equal(got.info.plan, ref.info.plan)),
            "plan_max_abs": max_abs(got.info.plan, ref.info.plan),
            "cost_max_abs": max_abs(got.info.costs, ref.info.costs), "z_max_abs": max_abs(got.z, ref.z),
            "z_max_abs_fp32": max_abs(got.z, prob.z_fp32), "z_scale": float(ref.z.float().abs().max())}


def failed_row(name: str, prob: Problem, exc: Exception) -> dict[str, Any]:
    return {"engine": name, "dtype": prob.target.dtype, "threads": prob.target.threads,
            "status": f"failed: {type(exc).__name__}", "error": f"{type(exc).__name__}: {exc}"}


def dtype_rows(opts: EnginesBench, fp32: CapeModel, dtype: str) -> list[dict[str, Any]]:
    """Eager first (every other row is set against it), then each engine of `opts.engines`."""
    prob = problem(opts, fp32, dtype)
    ref = measure(REFERENCE, prob, opts.repeats)
    rows = [row(REFERENCE, prob, ref, ref)]
    for name in opts.engines:
        try:
            rows.append(row(name, prob, measure(name, prob, opts.repeats), ref))
        except Exception as exc:  # an engine's failure is a result: record it, go on with the others
            rows.append(failed_row(name, prob, exc))
        print(f"  {dtype} {name}: {rows[-1]['status']}", flush=True)
    return rows


# --- the command ---------------------------------------------------------------------------------------

COLUMNS = [("engine", "engine"), ("dtype", "dtype"), ("threads", "threads"), ("build s", "build_s"),
           ("fwd ms", "fwd_ms"), ("fwd x eager", "fwd_ratio"), ("plan ms", "plan_ms"), ("plan x eager", "plan_ratio"),
           ("same elites", "same_elites"), ("plan |d|", "plan_max_abs"), ("cost |d|", "cost_max_abs"),
           ("z |d|", "z_max_abs"), ("z |d| fp32", "z_max_abs_fp32"), ("status", "status")]


def print_rows(rows: Sequence[dict[str, Any]], opts: EnginesBench) -> None:
    print_table(f"engines: preset {opts.preset}, H = {opts.horizon}, N = {opts.samples}, K = {opts.elites}, "
                f"J = {opts.iterations}; medians of {opts.repeats}; x eager = engine ms / eager ms (same dtype); "
                "|d| = max abs difference vs eager of the same dtype (z |d| fp32: vs fp32 eager)",
                [h for h, _ in COLUMNS], [[_cell(r.get(key)) for _, key in COLUMNS] for r in rows])
    for r in rows:
        if "error" in r:
            print(f"{r['engine']} {r['dtype']}: {r['error'].splitlines()[0][:300]}")


def _cell(value: Any) -> Any:
    if value is None:
        return "-"
    if isinstance(value, float) and value != 0 and abs(value) < 0.01:
        return f"{value:.1e}"
    return value


def versions() -> dict[str, str | None]:
    """The engines' package versions (None: not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    found: dict[str, str | None] = {}
    for package in EXTRAS["engines"]:  # module names that are also the distributions' names
        try:
            found[package] = version(package)
        except PackageNotFoundError:
            found[package] = None
    return found


def run(opts: EnginesBench) -> int:
    """Measure every dtype's rows, print the table, write the JSON (`opts.json`)."""
    setup(opts)
    fp32 = bench_model(opts.preset, "cpu")
    if opts.horizon > fp32.config.horizon:
        raise ValueError(f"EnginesBench.horizon={opts.horizon} exceeds preset {opts.preset}'s max horizon "
                         f"{fp32.config.horizon}")
    rows = [r for dtype in opts.dtypes for r in dtype_rows(opts, fp32, dtype)]
    print_rows(rows, opts)
    write_json(opts.json, {"environment": {**environment(), **cpu_environment(), "packages": versions()},
                           "options": opts.recorded(), "rows": rows})
    return 0
