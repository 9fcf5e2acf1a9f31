"""The Cross-Entropy Method over action sequences (paper Algorithm 1), batched for B problems at once.

In normalised action space: mu^0 = 0 (or a warm start), sigma^0 = 1; each of J iterations samples N
sequences (B, N, H, A), predicts all of them in one forward pass against contexts computed once per plan,
costs them by 1 - cos(g(z_hat_{t+H}), g(z_goal)), keeps the K lowest and refits mu, sigma.
`CEMConfig(space="latent")` measures the cosine before the projection head instead, 1 - cos(z_hat, z_goal):
the paper's cost lives in g's space, but on the demo model the latent cost plans far better in closed loop
(docs/evaluation.md), so the MPC evaluation and the server use it by default.
Returns the first m actions of mu^J in raw units, and a `PlanInfo`.

    >>> actions, info = plan_images(model, frame, goal_frame, CEMConfig(horizon=3))  # doctest: +SKIP

Problem b of a lockstep batch draws its noise from its own generator seeded with seeds[b], so a batch
of B plans gives the same actions as B separate plans with the same seeds (up to float rounding).
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from cape.errors import CapeInputError
from cape.model import CapeModel, Context
from cape.state import cost_weights

COST_MODES = ("final", "all")
COST_SPACES = ("projected", "latent", "state")

# A cost over normalised candidates (B, N, H, A) -> (B, N); `plan` uses the model's unless one is given.
CostFn = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class CEMConfig:
    horizon: int = 5  # H: length of the planned sequence
    samples: int = 300  # N candidates per iteration (paper: 300)
    elites: int = 10  # K (paper: 10)
    iterations: int = 15  # J (paper: 15)
    steps: int | None = None  # m: actions returned for execution; None = all H
    init_std: float = 1.0  # sigma^0 in normalised units
    # "final": cost on the last predicted step (paper); "all": mean cost over every predicted step
    cost: str = "final"
    bf16: bool = False  # bf16 autocast for the forward passes; costs and the refit stay fp32
    # "projected": cosine in the projection head's space, g(z) (paper); "latent": cosine of the decoder's
    # outputs z before g; "state": weighted squared distance of the state head's standardised features
    # (models trained with --state-weight). Goal tokens must come from `goal_tokens(..., space=<the same>)`.
    space: str = "projected"

    def __post_init__(self) -> None:
        for name in ("horizon", "samples", "elites", "iterations"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise CapeInputError(f"{name}={getattr(self, name)!r}: must be a positive integer", name)
        if self.elites < 2 or self.elites > self.samples:
            raise CapeInputError(f"elites={self.elites}: need 2 <= elites <= samples={self.samples}",
                                 "elites")
        if self.steps is not None and not 1 <= self.steps <= self.horizon:
            raise CapeInputError(f"steps={self.steps}: must be in [1, horizon={self.horizon}]", "steps")
        if not self.init_std > 0:
            raise CapeInputError(f"init_std={self.init_std}: must be > 0", "init_std")
        if self.cost not in COST_MODES:
            raise CapeInputError(f"cost={self.cost!r}: expected one of {COST_MODES}", "cost")
        if self.space not in COST_SPACES:
            raise CapeInputError(f"space={self.space!r}: expected one of {COST_SPACES}", "space")


@dataclass
class PlanInfo:
    plan: torch.Tensor  # (B, H, A) mu^J in raw units
    mean: torch.Tensor  # (B, H, A) mu^J in normalised units (shift it for the next warm start)
    std: torch.Tensor  # (B, H, A) sigma^J, normalised
    cost: torch.Tensor  # (B,) cost of mu^J
    costs: torch.Tensor  # (B, J) best candidate cost of each iteration
    timing_ms: dict[str, float] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=list)  # the seed of each problem (drawn when none was given)


@dataclass(frozen=True)
class Bounds:
    """Per-dimension action limits in raw units (tensors or sequences of floats)."""

    low: torch.Tensor  # (A,)
    high: torch.Tensor  # (A,)

    def __post_init__(self) -> None:
        # Accept lists so callers (and the wire format) need not build tensors themselves.
        object.__setattr__(self, "low", torch.as_tensor(self.low, dtype=torch.float32))
        object.__setattr__(self, "high", torch.as_tensor(self.high, dtype=torch.float32))
        if self.low.shape != self.high.shape or self.low.dim() != 1:
            raise CapeInputError(f"bounds low {tuple(self.low.shape)} and high {tuple(self.high.shape)} "
                                 "must be matching (A,) vectors", "bounds")
        if not (torch.isfinite(self.low).all() and torch.isfinite(self.high).all()):
            raise CapeInputError("bounds contain NaN or Inf", "bounds")
        if (self.low > self.high).any():
            i = int(torch.nonzero(self.low > self.high)[0])
            raise CapeInputError(f"bounds: low[{i}]={float(self.low[i])} > high[{i}]={float(self.high[i])}",
                                 "bounds")

    @classmethod
    def symmetric(cls, limit: float, dims: int) -> Bounds:
        """[-limit, limit] on every one of `dims` dimensions."""
        return cls(torch.full((dims,), -float(limit)), torch.full((dims,), float(limit)))


def goal_tokens(model: CapeModel, goal_ctx: Context, space: str) -> torch.Tensor:
    """Goal contexts -> empty-action goal tokens as unit vectors: u_g = g(z_g) (B, p), or z_g / |z_g| (B, d).

    `space` is required, and must be the plan's `CEMConfig.space`: where proj_dim == d (the demo and paper
    presets) a goal from the other space has the right shape and cannot be caught by `plan`.
    """
    return state_tokens(model, model.encode_state(goal_ctx), space)


def state_tokens(model: CapeModel, z: torch.Tensor, space: str) -> torch.Tensor:
    """Decoder outputs z (..., d) -> points of the cost space: unit vectors g(z) (..., p) or z / |z| (..., d),
    or the state head's standardised features (..., F)."""
    if space not in COST_SPACES:
        raise CapeInputError(f"space={space!r}: expected one of {COST_SPACES}", "space")
    if space == "state":
        return model.read_state(z)
    return model.project(z) if space == "projected" else torch.nn.functional.normalize(z, dim=-1)


def space_distance(model: CapeModel, u: torch.Tensor, goal: torch.Tensor, space: str) -> torch.Tensor:
    """u (..., D) and goal broadcastable -> (...): 1 - cos for the unit-vector spaces; for "state" the
    squared error of the standardised features, weighted by `cape.state.cost_weights`."""
    if space == "state":
        weights = torch.tensor(cost_weights(model.config.state_features), dtype=u.dtype, device=u.device)
        return (((u - goal) ** 2) * weights).sum(-1)
    return 1.0 - (u * goal).sum(-1)


def model_spaces(model: CapeModel) -> tuple[str, ...]:
    """The cost spaces `model` can plan in: "state" needs a state head."""
    return tuple(s for s in COST_SPACES if s != "state" or model.config.state_features)


def space_width(model: CapeModel, space: str) -> tuple[int, str]:
    """Width of a goal token in `space`, and its name for error messages."""
    cfg = model.config
    return {"projected": (cfg.proj_dim, "proj_dim"), "latent": (cfg.d_model, "d"),
            "state": (len(cfg.state_features), "state features")}[space]


@torch.no_grad()
def plan(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig, *, bounds: Bounds | None = None,
         warm_start: torch.Tensor | None = None, seeds: Sequence[int] | None = None,
         cost_fn: CostFn | None = None) -> tuple[torch.Tensor, PlanInfo]:
    """Plan for B problems in lockstep.

    ctx: Context of B current images; goal: (B, p) goal tokens (`goal_tokens`);
    warm_start: (B, H, A) normalised initial mean; seeds: B integers (problem b uses seeds[b]);
    cost_fn: replaces the model's cost (normalised (B, N, H, A) -> (B, N)), e.g. for tests.
    bounds: raw-unit limits; None = the model's recorded action range (`model.action_contract`), if any.
    Returns actions (B, m, A) in raw units and a PlanInfo.
    """
    t0 = time.perf_counter()
    bounds = bounds if bounds is not None else default_bounds(model)
    _check(model, ctx, goal, cfg, warm_start=warm_start, seeds=seeds)
    dev = ctx.tokens.device
    seeds = list(seeds) if seeds is not None else [secrets.randbits(63) for _ in range(ctx.batch)]
    lo, hi = _normalised_bounds(model, bounds, dev)
    costs = cost_fn or (lambda cand: candidate_costs(model, ctx, goal, cand, cfg))
    mu, sigma, best = cem_loop(costs, _initial_mean(model, ctx, cfg, warm_start), cfg, seeds, (lo, hi))
    final = costs(mu[:, None])[:, 0]
    raw = _clip_raw(model.denormalize_actions(mu), bounds)
    info = PlanInfo(plan=raw, mean=mu, std=sigma, cost=final, costs=best, seeds=seeds,
                    timing_ms={"plan": 1000 * (time.perf_counter() - t0)})
    return raw[:, :cfg.steps or cfg.horizon], info


def cem_loop(costs: CostFn, mu: torch.Tensor, cfg: CEMConfig, seeds: Sequence[int],
             limits: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """J iterations of sample, cost, select, refit from mean mu (B, H, A) -> (mu^J, sigma^J, best (B, J))."""
    B, H, A = mu.shape
    gens = [torch.Generator(device="cpu").manual_seed(int(s)) for s in seeds]
    sigma = torch.full_like(mu, cfg.init_std)
    best = torch.empty(B, cfg.iterations, device=mu.device)
    for j in range(cfg.iterations):
        # Noise is drawn on the CPU per problem, so a problem's plan does not depend on its batch-mates.
        noise = torch.stack([torch.randn(cfg.samples, H, A, generator=g) for g in gens]).to(mu.device)
        cand = torch.clamp(mu[:, None] + sigma[:, None] * noise, *limits)  # (B, N, H, A)
        cost = costs(cand)
        elites, best[:, j] = select_elites(cand, cost, cfg.elites)
        mu, sigma = refit(elites)
    return mu, sigma, best


def select_elites(cand: torch.Tensor, cost: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cand (B, N, H, A), cost (B, N) -> the k lowest-cost candidates (B, k, H, A), and the best cost (B,)."""
    top = cost.topk(k, dim=1, largest=False)  # sorted ascending
    index = top.indices[..., None, None].expand(-1, -1, *cand.shape[2:])
    return torch.gather(cand, 1, index), top.values[:, 0]


def refit(elites: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """elites (B, K, H, A) -> mean and unbiased (K - 1) standard deviation, as Algorithm 1."""
    return elites.mean(dim=1), elites.std(dim=1)


def candidate_costs(model: CapeModel, ctx: Context, goal: torch.Tensor, cand: torch.Tensor,
                    cfg: CEMConfig) -> torch.Tensor:
    """cand: (B, N, H, A) normalised -> costs (B, N), one batched forward pass."""
    with torch.autocast(ctx.tokens.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
        # (B, N, d) for a cost on the final step, (B, N, H, d) for one on every step
        z = model.predict_final(ctx, cand) if cfg.cost == "final" else model.predict(ctx, cand)
        u = state_tokens(model, z, cfg.space).float()
    g = goal.float()[:, None] if cfg.cost == "final" else goal.float()[:, None, None]
    dist = space_distance(model, u, g, cfg.space)
    return dist if cfg.cost == "final" else dist.mean(-1)


@torch.no_grad()
def plan_images(model: CapeModel, images: torch.Tensor, goals: torch.Tensor, cfg: CEMConfig,
                **kwargs: object) -> tuple[torch.Tensor, PlanInfo]:
    """images, goals: (B, h, w, 3) uint8 camera frames -> `plan` (encoding time in info.timing_ms)."""
    t0 = time.perf_counter()
    ctx = model.context(images)
    goal = goal_tokens(model, model.context(goals), cfg.space)
    encode_ms = 1000 * (time.perf_counter() - t0)
    actions, info = plan(model, ctx, goal, cfg, **kwargs)  # type: ignore[arg-type]
    info.timing_ms["encode"] = encode_ms
    return actions, info


def default_bounds(model: CapeModel) -> Bounds | None:
    """The bounds of the model's training actions (its action contract); None where none was recorded."""
    contract = model.action_contract
    return None if contract is None else Bounds(list(contract.low), list(contract.high))


def _initial_mean(model: CapeModel, ctx: Context, cfg: CEMConfig,
                  warm_start: torch.Tensor | None) -> torch.Tensor:
    dev = ctx.tokens.device
    if warm_start is not None:
        return warm_start.to(dev, torch.float32).clone()
    return torch.zeros(ctx.batch, cfg.horizon, model.config.action_dim, device=dev)


def _normalised_bounds(model: CapeModel, bounds: Bounds | None,
                       dev: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    if bounds is None:
        inf = torch.full((model.config.action_dim,), float("inf"), device=dev)
        return -inf, inf
    if bounds.low.shape[0] != model.config.action_dim:
        raise CapeInputError(f"bounds have {bounds.low.shape[0]} dims, the model's actions "
                             f"{model.config.action_dim}", "bounds")
    lo = model.normalize_actions(bounds.low.to(dev, torch.float32))
    hi = model.normalize_actions(bounds.high.to(dev, torch.float32))
    return lo, hi


def _clip_raw(raw: torch.Tensor, bounds: Bounds | None) -> torch.Tensor:
    """Clip again in raw units: normalise-then-denormalise can overshoot a bound by a rounding error."""
    if bounds is None:
        return raw
    return torch.clamp(raw, bounds.low.to(raw.device), bounds.high.to(raw.device))


def _check(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig, *,
           warm_start: torch.Tensor | None, seeds: Sequence[int] | None) -> None:
    batch, horizon = ctx.batch, cfg.horizon
    if horizon > model.config.horizon:
        raise CapeInputError(f"horizon={horizon} exceeds the model's max horizon {model.config.horizon}",
                             "horizon")
    if cfg.space == "state" and not model.config.state_features:
        model.read_state(goal)  # raises: the model has no state head
    dim, name = space_width(model, cfg.space)
    if goal.dim() != 2 or goal.shape[0] != batch or goal.shape[1] != dim:
        raise CapeInputError(f"goal tokens must be (B, {name}) = {(batch, dim)} for space={cfg.space!r}, "
                             f"got {tuple(goal.shape)}; make them with goal_tokens(model, ctx, space)", "goal")
    if warm_start is not None:
        _check_warm_start(warm_start, (batch, horizon, model.config.action_dim))
    if seeds is not None and len(seeds) != batch:
        raise CapeInputError(f"seeds: {len(seeds)} given for {batch} problems", "seed")


def _check_warm_start(warm_start: torch.Tensor, shape: tuple[int, int, int]) -> None:
    if tuple(warm_start.shape) != shape:
        raise CapeInputError(f"warm_start must be (B, H, A) = {shape}, got {tuple(warm_start.shape)}",
                             "warm_start")
    if not torch.isfinite(warm_start).all():
        raise CapeInputError("warm_start contains NaN or Inf", "warm_start")
