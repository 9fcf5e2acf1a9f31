"""`cape bench predict`: one batched predict of N sequences, with the cached K/V context vs the plain one.

The plain context (`Context.uncached()`) makes `predict` recompute every decoder layer's cross-attention
keys/values for each of the N candidates; the cached one computes them once per image. Image encoding is
excluded: random encoder features stand in for an encoded image. Random weights (`pretrained=False`):
speed does not depend on the weights' values.

    cape bench predict --preset paper --repeats 5
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch

from cape import fused
from cape.atomic import write_json
from cape.bench.options import BenchOptions, at_least, each_at_least, one_of
from cape.config import PRESETS, CapeConfig
from cape.model import CapeModel, Context
from cape.plan.cem import DEFAULTS
from cape.threads import install

HORIZONS = (1, 3, 5)
QUICK_REPEATS = 5  # `quick`'s repeats


@dataclass(frozen=True, kw_only=True)
class PredictBench(BenchOptions):
    """`cape bench predict`'s options. These defaults are the command's (N is CEM's `DEFAULTS.samples`)."""

    preset: str = "paper"  # random weights of this preset
    samples: int = DEFAULTS.samples  # N sequences per predict
    horizons: tuple[int, ...] = HORIZONS
    repeats: int = 7  # timed runs per cell (the median is reported)
    quick: bool = False  # 5 repeats

    def __post_init__(self) -> None:
        super().__post_init__()
        one_of(self, "preset", PRESETS)
        at_least(self, "samples", 1)
        at_least(self, "repeats", 1)
        each_at_least(self, "horizons", 1)

    def measured(self) -> PredictBench:
        """The options as run: `quick` times 5 repeats; a new object, the caller's stays as it was."""
        return replace(self, repeats=QUICK_REPEATS) if self.quick else self


# --- helpers shared with `cape bench plan` ---------------------------------------------------------------


def bench_model(preset: str, device: str) -> CapeModel:
    """A model of `preset` with random weights (no download), in eval mode on `device`."""
    return CapeModel(CapeConfig.preset(preset), pretrained=False).eval().to(device)


@torch.no_grad()
def random_context(model: CapeModel, batch: int, seed: int) -> Context:
    """Context of `batch` random encoder feature maps: the image encoder is not part of what we time."""
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(batch, cfg.num_tokens, cfg.encoder_dim, generator=g)
    return model.context_from_features(feats.to(model.action_mean.device))


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of `fn` in ms over `repeats` runs after `warmup` untimed ones (shared cores swing)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync()
        t0 = time.perf_counter()
        fn()
        _sync()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def setup(opts: BenchOptions) -> None:
    """Every bench's threads and seed, set before anything is built or timed."""
    install(opts.threads)
    torch.manual_seed(opts.seed)


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """A plain-text table, right-aligned numbers (it pastes into Markdown as a code block)."""
    cells = [[_fmt(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
    print(f"\n{title}")
    print("  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True)))
    for r in cells:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 10 else f"{v:.2f}"
    return str(v)


def environment() -> dict[str, Any]:
    """What the numbers were measured on."""
    dev = torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu"
    return {"torch": torch.__version__, "threads": torch.get_num_threads(), "device_name": dev,
            "fused_bf16_mlp": fused.available()}  # whether bf16 CPU rows ran the fused MLP (cape.fused)


# --- this benchmark --------------------------------------------------------------------------------------


@torch.no_grad()
def time_predict(model: CapeModel, ctx: Context, samples: int, horizon: int, repeats: int) -> float:
    """Median ms of one predict of (1, samples, horizon, A) actions against `ctx`."""
    g = torch.Generator().manual_seed(horizon)
    acts = torch.randn(1, samples, horizon, model.config.action_dim, generator=g).to(ctx.tokens.device)
    return median_ms(lambda: model.predict(ctx, acts), repeats)


def predict_rows(model: CapeModel, samples: int, horizons: Sequence[int], repeats: int,
                 seed: int) -> list[dict[str, float]]:
    ctx = random_context(model, 1, seed)
    rows = []
    for h in horizons:
        cached = time_predict(model, ctx, samples, h, repeats)
        plain = time_predict(model, ctx.uncached(), samples, h, repeats)
        rows.append({"horizon": h, "cached_ms": cached, "plain_ms": plain, "ratio": plain / cached})
    return rows


def run(opts: PredictBench) -> int:
    """Measure, print the table, write the JSON (`opts.json`); `quick`'s cut is applied to a copy."""
    opts = opts.measured()
    setup(opts)
    model = bench_model(opts.preset, opts.device)
    horizons = [h for h in opts.horizons if h <= model.config.horizon]
    rows = predict_rows(model, opts.samples, horizons, opts.repeats, opts.seed)
    print_table(f"predict: preset {opts.preset}, N = {opts.samples}, median of {opts.repeats} runs (ms)",
                ["H", "cached", "plain", "plain/cached"],
                [[r["horizon"], r["cached_ms"], r["plain_ms"], r["ratio"]] for r in rows])
    write_json(opts.json, {"preset": opts.preset, "samples": opts.samples, "repeats": opts.repeats,
                           "environment": environment(), "rows": rows})
    return 0
