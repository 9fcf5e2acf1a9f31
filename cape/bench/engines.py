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

import argparse
import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from cape.bench.engine_backends import ENGINES, EngineTarget, Forward
from cape.bench.plan import cpu_environment
from cape.bench.predict import (
    bench_model,
    environment,
    median_ms,
    print_table,
    random_context,
    setup,
    write_json,
)
from cape.dtype import TORCH_DTYPES
from cape.extras import EXTRAS
from cape.model import CapeModel
from cape.plan.cem import (
    CEMConfig,
    CostFn,
    PlanInfo,
    goal_tokens,
    plan,
    space_distance,
    state_tokens,
)

__all__ = ["engine_costs", "run"]

REFERENCE = "eager"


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
def problem(args: argparse.Namespace, fp32: CapeModel, dtype: str) -> Problem:
    model = fp32 if dtype == "fp32" else copy.deepcopy(fp32).cast(TORCH_DTYPES[dtype])
    cfg = CEMConfig(horizon=args.horizon, samples=args.samples, elites=args.elites, iterations=args.iterations,
                    space=args.space)
    ctx = random_context(model, 1, args.seed)
    goal = goal_tokens(model, random_context(model, 1, args.seed + 1), args.space)
    noise = torch.randn(args.samples, args.horizon, model.config.action_dim,
                        generator=torch.Generator().manual_seed(0))
    cand = noise[None]  # cem_loop's first candidates for seeds=[0]: 0 + 1 * noise, unclipped
    z_fp32 = fp32.predict_final(random_context(fp32, 1, args.seed), cand).float()
    target = EngineTarget(fp32, model, ctx, args.horizon, dtype, torch.get_num_threads())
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


def dtype_rows(args: argparse.Namespace, fp32: CapeModel, dtype: str) -> list[dict[str, Any]]:
    prob = problem(args, fp32, dtype)
    ref = measure(REFERENCE, prob, args.repeats)
    rows = [row(REFERENCE, prob, ref, ref)]
    for name in args.engines:
        try:
            rows.append(row(name, prob, measure(name, prob, args.repeats), ref))
        except Exception as exc:  # an engine's failure is a result: record it, go on with the others
            rows.append(failed_row(name, prob, exc))
        print(f"  {dtype} {name}: {rows[-1]['status']}", flush=True)
    return rows


# --- the command ---------------------------------------------------------------------------------------

COLUMNS = [("engine", "engine"), ("dtype", "dtype"), ("threads", "threads"), ("build s", "build_s"),
           ("fwd ms", "fwd_ms"), ("fwd x eager", "fwd_ratio"), ("plan ms", "plan_ms"), ("plan x eager", "plan_ratio"),
           ("same elites", "same_elites"), ("plan |d|", "plan_max_abs"), ("cost |d|", "cost_max_abs"),
           ("z |d|", "z_max_abs"), ("z |d| fp32", "z_max_abs_fp32"), ("status", "status")]


def print_rows(rows: Sequence[dict[str, Any]], args: argparse.Namespace) -> None:
    print_table(f"engines: preset {args.preset}, H = {args.horizon}, N = {args.samples}, K = {args.elites}, "
                f"J = {args.iterations}; medians of {args.repeats}; x eager = engine ms / eager ms (same dtype); "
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


def run(args: argparse.Namespace) -> int:
    if args.device != "cpu":
        raise ValueError(f"--device {args.device}: cape bench engines measures CPU inference engines (use cpu)")
    setup(args)
    fp32 = bench_model(args.preset, "cpu")
    if args.horizon > fp32.config.horizon:
        raise ValueError(f"--horizon {args.horizon} exceeds preset {args.preset}'s max horizon {fp32.config.horizon}")
    rows = [r for dtype in args.dtypes for r in dtype_rows(args, fp32, dtype)]
    print_rows(rows, args)
    options = {k: v for k, v in vars(args).items() if k not in ("func", "command", "bench_command", "json")}
    write_json(args.json, {"environment": {**environment(), **cpu_environment(), "packages": versions()},
                           "options": options, "rows": rows})
    return 0
