"""What the lever A/B scripts (scripts/ab-*.py) share: one plan under each arm in alternation, and the rows
printed and, with --json, written."""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from cape import PUSHT_CHECKPOINT
from cape.bench.plan import problems
from cape.bench.predict import bench_model
from cape.blocks import KV, CrossAttention
from cape.checkpoint import load_model
from cape.dtype import TORCH_DTYPES
from cape.images import read_frame
from cape.plan import cem

FRAMES = Path(__file__).resolve().parents[1] / "clients" / "examples"  # the README's example frame and goal


def one_plan(model: Any, ctx: Any, goal: torch.Tensor, cfg: cem.CEMConfig) -> tuple[Any, float]:
    """((actions, info), ms) of one cached-K/V CEM plan, seed 0."""
    t0 = time.perf_counter()
    with torch.no_grad():
        out = cem.plan(model, ctx, goal, cfg, seeds=[0])
    return out, 1000 * (time.perf_counter() - t0)


def alternate(spec: str, rounds: int, arm: Callable[[bool], None], names: tuple[str, str]) -> dict[str, Any]:
    """Cell `preset:space:dtype:horizon` (random weights and features) through `compare`, its name added."""
    preset, space, dtype, horizon = spec.split(":")
    model = bench_model(preset, "cpu").cast(TORCH_DTYPES[dtype])
    cfg = cem.CEMConfig(horizon=int(horizon), space=space)
    ctx, goal = problems(model, 1, 0, space)
    return {"cell": spec, **compare(model, ctx, goal, cfg, rounds, arm, names)}


def compare(model: Any, ctx: Any, goal: torch.Tensor, cfg: cem.CEMConfig, rounds: int,
            arm: Callable[[bool], None], names: tuple[str, str]) -> dict[str, Any]:
    """One plan with `arm(False)`, one with `arm(True)`, `rounds` times, so a noisy neighbour slows both alike.
    Medians of each, the median per-round ratio (False over True) and the plans' agreement."""
    plans, times = {}, {False: [], True: []}
    for on in (False, True):  # warm-up, and the plans compared
        arm(on)
        plans[on] = one_plan(model, ctx, goal, cfg)[0]
    for _ in range(rounds):
        for on in (False, True):
            arm(on)
            times[on].append(one_plan(model, ctx, goal, cfg)[1])
    ratios = [a / b for a, b in zip(times[False], times[True], strict=True)]
    return {f"{names[0]}_ms": statistics.median(times[False]), f"{names[1]}_ms": statistics.median(times[True]),
            "speedup": statistics.median(ratios), "rounds": rounds,
            "max_action_diff": float((plans[True][0] - plans[False][0]).abs().max()),
            "max_best_cost_diff": float((plans[True][1].costs - plans[False][1].costs).abs().max())}


def compare_checkpoint(checkpoint: Path, bf16: bool, rounds: int, arm: Callable[[Any, bool], None],
                       names: tuple[str, str]) -> dict[str, Any]:
    """A trained checkpoint's default plan (space, H, N, J) from the example frames through `compare`, the frames
    encoded once and the CEM plan alone timed; `arm(model, on)` sets each arm up."""
    model = load_model(checkpoint, bf16=bf16)
    cfg = cem.CEMConfig(space=cem.model_default_space(model.config))
    frame, goal = (read_frame(FRAMES / f"{n}.png")[None] for n in ("frame", "goal"))
    with torch.no_grad():
        ctx, goal_ctx = model.context(frame), model.context(goal)
        row = compare(model, ctx, cem.goal_tokens(model, goal_ctx, cfg.space), cfg, rounds,
                      lambda on: arm(model, on), names)
    return {"checkpoint": checkpoint.name, "dtype": "bf16" if bf16 else "fp32", "space": cfg.space, **row}


def run_checkpoint(doc: str, arm: Callable[[Any, bool], None], names: tuple[str, str], dtype: str) -> None:
    """The checkpoint A/B scripts' command line: --checkpoint (the bundled PushT model), --dtype (default `dtype`),
    --rounds, --threads; the row of `compare_checkpoint`, printed."""
    p = argparse.ArgumentParser(description=doc.split("\n\n", maxsplit=1)[0])
    p.add_argument("--checkpoint", type=Path, default=PUSHT_CHECKPOINT)
    p.add_argument("--dtype", choices=tuple(TORCH_DTYPES), default=dtype)
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    row = compare_checkpoint(args.checkpoint, args.dtype == "bf16", args.rounds, arm, names)
    print({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()})


def written_out(m: CrossAttention, x: torch.Tensor, kv: KV) -> torch.Tensor:
    """`m(x, kv)` with the attention written out (scores by one batched matmul over the heads, softmax, values by
    another) instead of SDPA: x (B, M, d) queries, kv (B, heads, T, hd) -> (B, M, d)."""
    B, M, d = x.shape
    k, v = kv
    q = m.q(x).view(B, M, m.heads, d // m.heads).transpose(1, 2)  # (B, h, M, hd)
    y = ((q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)).softmax(-1) @ v
    return m.proj(y.transpose(1, 2).reshape(B, M, d))


def run_cells(doc: str, arm: Callable[[bool], None], names: tuple[str, str], extra: dict[str, Any]) -> None:
    """The A/B scripts' command line: --cells (preset:space:dtype:horizon), --rounds, --threads, --json; each
    cell through `alternate`, its row with `extra` added."""
    p = argparse.ArgumentParser(description=doc.split("\n\n", maxsplit=1)[0])
    p.add_argument("--cells", nargs="+", default=["paper:projected:bf16:1", "paper:projected:bf16:5"],
                   help="preset:space:dtype:horizon")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    finish(args, [alternate(c, args.rounds, arm, names) | extra for c in args.cells])


def finish(args: argparse.Namespace, rows: list[dict[str, Any]]) -> None:
    """Print each row (floats to 4 places) and write {"options", "rows"} to args.json when it is set."""
    for r in rows:
        print({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}, flush=True)
    if args.json:
        args.json.write_text(json.dumps({"options": vars(args) | {"json": str(args.json)}, "rows": rows}, indent=2))
