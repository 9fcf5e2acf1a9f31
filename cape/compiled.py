"""The predictor's forward compiled by inductor (torch.compile) for the few shapes a planner repeats.

A CEM plan with a cost on the final step (the default; `latent` and `projected` spaces) calls `predict_final`
on (B, N, H, A) candidates once per iteration and on (B, 1, H, A) for the final mean. Inductor fuses the norms,
adds, softmax and GELU around the GEMMs: 1.4-1.6x faster plans at H = 5, none at H = 1 (docs/benchmarks.md,
"Lever 1"). Compiling costs 20-45 s per shape on two cores, ~6 s when inductor's on-disk cache (`cache_dir`)
already holds it. So only the shapes named in `allow` are compiled, the first time each is called; every other
shape, and anything that needs a gradient, runs eager. A server allows its default plan's shapes and compiles
them while it warms up; a batch of several robots' requests, or a request with other samples or horizon, plans
eagerly, with the same result up to float rounding.

    step = compile_predictor(model)          # model.predict_final now goes through it
    step.allow(batch=1, samples=300, horizon=5)
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch._dynamo.config
import torch._inductor.config

from cape.model import CapeModel, Context

__all__ = ["CACHE_ENV", "CompiledPredictor", "cache_dir", "compile_predictor"]

CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"  # inductor's own variable; set here only where the user has not


def cache_dir() -> Path:
    """Where compiled graphs persist between starts: $TORCHINDUCTOR_CACHE_DIR, else ~/.cache/cape/inductor
    (inductor's default, /tmp/torchinductor_<user>, is lost at each reboot and in each new container)."""
    given = os.environ.get(CACHE_ENV)
    if given:
        return Path(given)
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "cape" / "inductor"


Step = Callable[[Context, torch.Tensor], torch.Tensor]


@dataclass
class _Shapes:
    """One forward's compiled callable and the candidate shapes it may take (B, N, H)."""

    eager: Step
    compiled: Step
    allowed: set[tuple[int, ...]] = field(default_factory=set)
    seconds: dict[tuple[int, ...], float] = field(default_factory=dict)  # the first (compiling) call's

    def __call__(self, ctx: Context, actions: torch.Tensor) -> torch.Tensor:
        key = _key(ctx, actions)
        if key not in self.allowed or ctx.kv is None or torch.is_grad_enabled():  # no K/V: the naive path
            return self.eager(ctx, actions)
        if key in self.seconds:
            return self.compiled(ctx, actions)
        t0 = time.perf_counter()
        out = self.compiled(ctx, actions)
        self.seconds[key] = time.perf_counter() - t0
        return out


_GRAPHS = [0]  # the shapes allowed in this process: every model's `predict_final` is one code object to dynamo


def _make_room(graphs: int) -> None:
    """Raise dynamo's per-code-object graph limit (8) past every allowed shape: above it dynamo would run the
    method eagerly without a word, and a bench over presets, dtypes and horizons allows more."""
    _GRAPHS[0] += graphs
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, _GRAPHS[0] + 8)


def _key(ctx: Context, actions: torch.Tensor) -> tuple[int, ...] | None:
    """(B, N, H) of candidates (B, N, H, A), as CEM passes them; None for (B, H, A), another graph: eager."""
    return tuple(actions.shape[:3]) if actions.dim() == 4 else None


class CompiledPredictor:
    """`model.predict_final` through inductor for the shapes `allow` names (`predict`, which a cost over every
    step calls, stays eager).

    Compile after `CapeModel.cast` (the graphs are specialised to the weights' dtype). `seconds` records what
    each shape's first call took, compilation included, for the log.
    """

    def __init__(self, model: CapeModel) -> None:
        if model.training:
            raise ValueError("compile_predictor: call model.eval() first; training runs eager")
        if "predict_final" in vars(model):
            raise ValueError("compile_predictor: this model's predictor is compiled already (use its allow())")
        os.environ.setdefault(CACHE_ENV, str(cache_dir()))  # before inductor's first use, which fixes its own
        # the kernels follow torch.set_num_threads (CAPE_THREADS=auto changes it) instead of the count at compile
        torch._inductor.config.cpp.dynamic_threads = True
        self.model = model
        self.forwards = {name: _Shapes(getattr(model, name), torch.compile(getattr(model, name), dynamic=False))
                         for name in ("predict_final",)}
        for name, forward in self.forwards.items():
            setattr(model, name, forward)  # an instance attribute: the class's method is what it calls eagerly

    def remove(self) -> None:
        """Back to the eager methods (a compile that failed: no C++ compiler, an inductor error)."""
        for name in self.forwards:
            self.model.__dict__.pop(name, None)

    def allow(self, batch: int, samples: int, horizon: int) -> None:
        """Compile (on first use) the shapes of a plan of `batch` problems, `samples` candidates, `horizon` steps:
        the N candidates of each iteration and the final mean."""
        if min(batch, samples, horizon) < 1:
            raise ValueError(f"allow(batch={batch}, samples={samples}, horizon={horizon}): each must be >= 1")
        for forward in self.forwards.values():
            new = {(batch, samples, horizon), (batch, 1, horizon)} - forward.allowed
            forward.allowed |= new
            _make_room(len(new))

    def warm(self, ctx: Context) -> float:
        """Compile now, on zero actions, every allowed shape of `ctx`'s batch size, so that no timed plan pays for
        it; returns the seconds it took."""
        t0 = time.perf_counter()
        with torch.no_grad():
            for forward in self.forwards.values():
                for b, n, h in sorted(forward.allowed):
                    if b == ctx.batch:
                        forward(ctx, torch.zeros(b, n, h, self.model.config.action_dim, device=ctx.tokens.device))
        return time.perf_counter() - t0

    def plan_seconds(self, batch: int, samples: int, horizon: int) -> float:
        """What the first calls of one plan's shapes (`allow`'s) took, compiling them; 0 before any."""
        shapes = {(batch, samples, horizon), (batch, 1, horizon)}
        return sum(s for f in self.forwards.values() for key, s in f.seconds.items() if key in shapes)

    @property
    def seconds(self) -> dict[str, float]:
        """'forward B x N x H' -> seconds its first call took (compiling it, or loading it from `cache_dir`)."""
        return {f"{name} {'x'.join(map(str, key))}": s for name, f in self.forwards.items()
                for key, s in f.seconds.items()}


def compile_predictor(model: CapeModel) -> CompiledPredictor:
    """Route `model`'s predictor forwards through inductor for the shapes later allowed (see the module)."""
    return CompiledPredictor(model)
