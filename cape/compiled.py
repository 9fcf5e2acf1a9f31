"""The predictor's forward compiled by inductor (torch.compile) for the few shapes a planner repeats.

A CEM plan with a cost on the final step (the default; `latent` and `projected` spaces) calls `predict_final`
on (B, N, H, A) candidates once per iteration and on (B, 1, H, A) for the final mean. What is compiled is its
forward, `decode_final`, after the input checks, so that each call is one graph. Inductor fuses the norms,
adds, softmax and the decoder's few-token attention (`cape.blocks._attend`) into loops of its own around the GEMMs.
Compiling costs 20-65 s per model on two cores, 6-18 s when inductor's on-disk cache (`cache_dir`) already holds
it. So only the shapes named in `allow` are compiled, the first time each is called; every other shape, and
anything that needs a gradient, runs eager. A server allows its default plan's shapes and compiles them while it
warms up; a batch of several robots' requests, or a request with other samples or horizon, plans eagerly, with the
same result up to float rounding.

    step = compile_predictor(model)          # model.predict_final's forward now goes through it
    step.allow(batch=1, samples=300, horizon=5)

The graphs are compiled with inductor's freezing: the weights become constants of the graph, laid out once for
oneDNN's linear with the bias and GELU inside it (as `cape.fused` does eagerly) and the residual add too. Dynamo decides
whether to keep the parameters as constants from inductor's global `freezing` flag, not from the options given
to `torch.compile` (pytorch/pytorch#139272), so `compile_predictor` sets the flag for the process; it applies only
to graphs compiled without a gradient. By A/B on a 2-core AVX512-BF16 CPU, compiled plans are 1.33x faster than
eager at the demo's width in bf16, 1.03-1.10x at paper scale in bf16 and 1.05x in fp32; unfrozen (as before
session 24), the demo's bf16 plan was 0.96x eager's (docs/benchmarks.md, "Session 24"). So compile after the last
change to the weights (`cast`, a load): the frozen copies would not see a later write.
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
NAME = "decode_final"  # the one forward compiled (`predict`, which a cost over every step calls, stays eager)


def _plan_shapes(batch: int, samples: int, horizon: int) -> set[tuple[int, int, int]]:
    """(B, N, H) of one CEM plan's predictor calls: the N candidates of each iteration and the final mean."""
    return {(batch, samples, horizon), (batch, 1, horizon)}


@dataclass
class _Shapes:
    """The forward's compiled callable and the candidate shapes it may take (B, N, H)."""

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


def _key(ctx: Context, actions: torch.Tensor) -> tuple[int, ...]:
    """(B, N, H) of checked candidates (B, N, H, A)."""
    return tuple(actions.shape[:3])


class CompiledPredictor:
    """`model.predict_final`'s forward (`decode_final`) through inductor for the shapes `allow` names (`predict`,
    which a cost over every step calls, stays eager).

    Compile after `CapeModel.cast` and any load (the graphs hold the weights as constants). `seconds` records what
    each shape's first call took, compilation included, for the log.
    """

    def __init__(self, model: CapeModel, freezing: bool = True) -> None:
        if model.training:
            raise ValueError("compile_predictor: call model.eval() first; training runs eager")
        if NAME in vars(model):
            raise ValueError("compile_predictor: this model's predictor is compiled already (use its allow())")
        os.environ.setdefault(CACHE_ENV, str(cache_dir()))  # before inductor's first use, which fixes its own
        # the kernels follow torch.set_num_threads (CAPE_THREADS=auto changes it) instead of the count at compile
        torch._inductor.config.cpp.dynamic_threads = True
        torch._inductor.config.freezing = freezing  # read by dynamo itself (see the module)
        self.model = model
        self.forward = _Shapes(model.decode_final, torch.compile(model.decode_final, dynamic=False))
        setattr(model, NAME, self.forward)  # an instance attribute: the class's method is what it calls eagerly

    def remove(self) -> None:
        """Back to the eager method (a compile that failed: no C++ compiler, an inductor error)."""
        vars(self.model).pop(NAME, None)

    def allow(self, batch: int, samples: int, horizon: int) -> None:
        """Compile (on first use) the shapes of a plan of `batch` problems, `samples` candidates, `horizon` steps:
        the N candidates of each iteration and the final mean."""
        if min(batch, samples, horizon) < 1:
            raise ValueError(f"allow(batch={batch}, samples={samples}, horizon={horizon}): each must be >= 1")
        new = _plan_shapes(batch, samples, horizon) - self.forward.allowed
        self.forward.allowed |= new
        _make_room(len(new))

    def warm(self) -> float:
        """Compile now every allowed shape, on zero actions against a black frame's context, so that no request
        or timed plan pays for it; returns the seconds it took."""
        t0 = time.perf_counter()
        cfg, device = self.model.config, self.model.action_mean.device
        with torch.no_grad():
            for b, n, h in sorted(self.forward.allowed):
                frames = torch.zeros(b, cfg.image_size, cfg.image_size, 3, dtype=torch.uint8, device=device)
                self.forward(self.model.context(frames), torch.zeros(b, n, h, cfg.action_dim, device=device))
        return time.perf_counter() - t0

    def plan_seconds(self, batch: int, samples: int, horizon: int) -> float:
        """What the first calls of one plan's shapes (`allow`'s) took, compiling them; 0 before any."""
        shapes = _plan_shapes(batch, samples, horizon)
        return sum(s for key, s in self.forward.seconds.items() if key in shapes)

    @property
    def seconds(self) -> dict[str, float]:
        """'decode_final B x N x H' -> seconds its first call took (compiling it, or loading it from `cache_dir`)."""
        return {f"{NAME} {'x'.join(map(str, key))}": s for key, s in self.forward.seconds.items()}


def compile_predictor(model: CapeModel, freezing: bool = True) -> CompiledPredictor:
    """Route `model.predict_final`'s forward through inductor for the shapes later allowed (see the module);
    `freezing=False` compiles the weights as graph inputs instead (for an A/B; it sets the process's flag too)."""
    return CompiledPredictor(model, freezing)
