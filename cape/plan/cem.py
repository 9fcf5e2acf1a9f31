"""The Cross-Entropy Method over action sequences (paper Algorithm 1), batched for B problems at once.

In normalised action space: mu^0 = 0 (or a warm start), sigma^0 = 1; each of J iterations samples N
sequences (B, N, H, A), predicts all of them in one forward pass against contexts computed once per plan,
costs them (`cape.plan.costs`: by default 1 - cos(z_hat_{t+H}, z_goal) before the projection head, the
"latent" space; the paper's 1 - cos(g(z_hat_{t+H}), g(z_goal)) is `space="projected"`: on the demo model the
latent cost plans far better in closed loop, docs/evaluation.md), keeps the K lowest and refits mu, sigma.
Returns the first m actions of mu^J in raw units, and a `PlanInfo`.

    >>> actions, info = plan_images(model, frame, goal_frame, CEMConfig(horizon=3))  # doctest: +SKIP

Problem b of a lockstep batch draws its noise from its own generator seeded with seeds[b], so a batch
of B plans gives the same actions as B separate plans with the same seeds (up to float rounding).
"""

from __future__ import annotations

import dataclasses
import secrets
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Final

import torch

from cape.bounds import Bounds
from cape.config import CapeConfig
from cape.errors import CapeInputError
from cape.model import CapeModel, Context
from cape.plan.costs import (
    COST_MODES,
    COST_SPACES,
    candidate_costs,
    check_name,
    goal_tokens,
    model_spaces,
    space_distance,
    space_horizon,
    space_width,
    state_tokens,
)
from cape.threads import timed

__all__ = ["COST_MODES", "COST_SPACES", "DEFAULTS", "Bounds", "CEMConfig", "CostFn", "PlanInfo", "candidate_costs",
           "cem_loop", "default_bounds", "default_elites", "goal_tokens", "model_default_space", "model_spaces", "plan",
           "plan_images",
           "refit", "select_elites", "space_distance", "space_width", "state_tokens"]

# A cost over normalised candidates (B, N, H, A) -> (B, N); `plan` uses the model's unless one is given.
CostFn = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class CEMConfig:
    """The planner's knobs. These field defaults are CAPE's CEM defaults, everywhere: the CLI commands, the
    evaluations, the benches and the server's settings read them (`DEFAULTS`), none retypes them."""

    horizon: int = 5  # H: length of the planned sequence
    samples: int = 300  # N candidates per iteration (paper: 300)
    elites: int = 10  # K (paper: 10)
    iterations: int = 15  # J (paper: 15)
    steps: int | None = None  # m: actions returned for execution; None = all H
    init_std: float = 1.0  # sigma^0 in normalised units
    # a name in cape.plan.costs.COST_MODES: "final", cost on the last predicted step (paper); "all", the mean
    cost: str = "final"
    # a name in cape.plan.costs.COST_SPACES: "latent", cosine of the decoder's outputs z before g (the best in
    # closed loop on the demo model, docs/evaluation.md); "projected", in the projection head's space g(z)
    # (paper); "state", the state head's features. Goal tokens must come from `goal_tokens(..., space=<the same>)`.
    space: str = "latent"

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
        check_name("cost", self.cost, COST_MODES)
        check_name("space", self.space, COST_SPACES)


DEFAULTS: Final = CEMConfig()  # the one set of CEM defaults: read `DEFAULTS.samples`, never write 300
_SLACK: Final = 1e-5  # normalised units: a prefix action exactly at a bound may round a hair past it


def model_default_space(config: CapeConfig) -> str:
    """The cost space a plan of this model uses when none is named: "dynamics" for a model with a dynamics head,
    "keypoints" for one with a keypoint dynamics head (each fitted to plan there, and it plans best there:
    docs/evaluation.md), else `DEFAULTS.space`."""
    if config.dynamics_frame:
        return "dynamics"
    return "keypoints" if config.keypoint_dynamics_hidden else DEFAULTS.space


def default_elites(samples: int, elites: int = DEFAULTS.elites) -> int:
    """K for a plan that leaves it unset: the default K, at most N, so a small N stays a valid config."""
    return min(elites, samples)


@dataclass
class PlanInfo:
    plan: torch.Tensor  # (B, H, A) mu^J in raw units
    mean: torch.Tensor  # (B, H, A) mu^J in normalised units (shift it for the next warm start)
    std: torch.Tensor  # (B, H, A) sigma^J, normalised
    cost: torch.Tensor  # (B,) cost of mu^J
    costs: torch.Tensor  # (B, J) best candidate cost of each iteration
    timing_ms: dict[str, float] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=list)  # the seed of each problem (drawn when none was given)


@torch.no_grad()
def plan(model: CapeModel, ctx: Context, goal: torch.Tensor, cfg: CEMConfig, *, bounds: Bounds | None = None,
         warm_start: torch.Tensor | None = None, seeds: Sequence[int] | None = None,
         prefix: torch.Tensor | None = None, cost_fn: CostFn | None = None) -> tuple[torch.Tensor, PlanInfo]:
    """Plan for B problems in lockstep.

    ctx: Context of B current images; goal: (B, p) goal tokens (`goal_tokens`);
    warm_start: (B, H, A) normalised initial mean; seeds: B integers (problem b uses seeds[b]);
    prefix: (B, P, A) normalised actions the robot executes from ctx's frame before the plan's first one:
    predicted, kept fixed, and not part of the answer (P + H within the space's horizon);
    cost_fn: replaces the model's cost (normalised (B, N, P + H, A) -> (B, N)), e.g. for tests.
    bounds: raw-unit limits; None = the model's recorded action range (`model.action_contract`), if any.
    Returns actions (B, m, A) in raw units and a PlanInfo, both of the H planned steps after the prefix.
    """
    t0 = time.perf_counter()
    bounds = bounds if bounds is not None else default_bounds(model)
    P = 0 if prefix is None else prefix.shape[1]
    _check(model, ctx, goal, cfg, warm_start=warm_start, seeds=seeds, prefix=prefix)
    dev = ctx.tokens.device
    seeds = list(seeds) if seeds is not None else [secrets.randbits(63) for _ in range(ctx.batch)]
    lo, hi = _normalised_bounds(model, bounds, dev)
    if prefix is not None and ((prefix < lo - _SLACK) | (prefix > hi + _SLACK)).any():
        raise CapeInputError("prefix has actions outside the bounds: the robot would execute what the plan "
                             "cannot predict (fix: clip the prefix to the bounds it was planned within)", "prefix")
    full = dataclasses.replace(cfg, horizon=P + cfg.horizon, steps=None)  # what is predicted: prefix, then plan
    costs = cost_fn or (lambda cand: candidate_costs(model, ctx, goal, cand, full))
    mu0, sigma0 = _initial(model, ctx, cfg, warm_start, prefix)
    # the active thread controller (CAPE_THREADS=auto, --threads auto) times the N-candidate iterations only:
    # the final one-candidate cost is another work size, where a probe would teach it nothing
    mu, sigma, best = cem_loop(timed(costs), mu0, full, seeds, (lo, hi), sigma0)
    final = costs(mu[:, None])[:, 0]
    mu, sigma = mu[:, P:], sigma[:, P:]
    raw = _clip_raw(model.denormalize_actions(mu), bounds)
    info = PlanInfo(plan=raw, mean=mu, std=sigma, cost=final, costs=best, seeds=seeds,
                    timing_ms={"plan": 1000 * (time.perf_counter() - t0)})
    return raw[:, :cfg.steps or cfg.horizon], info


def cem_loop(costs: CostFn, mu: torch.Tensor, cfg: CEMConfig, seeds: Sequence[int],
             limits: tuple[torch.Tensor, torch.Tensor],
             sigma: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """J iterations of sample, cost, select, refit from mean mu (B, H, A) -> (mu^J, sigma^J, best (B, J)).

    sigma: (B, H, A) initial spread (default `cfg.init_std` everywhere); 0 keeps a step fixed at its mean (a
    prefix): its noise is still drawn, so fixing steps leaves the others' noise as it was."""
    B, H, A = mu.shape
    gens = [torch.Generator(device="cpu").manual_seed(int(s)) for s in seeds]
    sigma = torch.full_like(mu, cfg.init_std) if sigma is None else sigma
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


def _initial(model: CapeModel, ctx: Context, cfg: CEMConfig, warm_start: torch.Tensor | None,
             prefix: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """mu^0, sigma^0 (B, P + H, A): the prefix with no spread, then the warm start (or 0) with init_std."""
    dev = ctx.tokens.device
    mu = torch.zeros(ctx.batch, cfg.horizon, model.config.action_dim, device=dev)
    if warm_start is not None:
        mu = warm_start.to(dev, torch.float32).clone()
    sigma = torch.full_like(mu, cfg.init_std)
    if prefix is None:
        return mu, sigma
    fixed = prefix.to(dev, torch.float32)
    return torch.cat([fixed, mu], 1), torch.cat([torch.zeros_like(fixed), sigma], 1)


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
           warm_start: torch.Tensor | None, seeds: Sequence[int] | None, prefix: torch.Tensor | None) -> None:
    batch, horizon, limit = ctx.batch, cfg.horizon, space_horizon(model.config, cfg.space)
    if horizon > limit:
        raise CapeInputError(f"horizon={horizon} exceeds the model's max horizon {limit} in space={cfg.space!r}",
                             "horizon")
    if prefix is not None:
        check_prefix(prefix, batch, model.config.action_dim, limit - horizon)
    if not COST_SPACES[cfg.space].available(model.config):
        COST_SPACES[cfg.space].points(model, goal)  # raises, with the space's own fix (e.g. train a state head)
        raise CapeInputError(f"space={cfg.space!r}: this model cannot plan in it", "space")
    dim, name = space_width(model, cfg.space)
    if goal.dim() != 2 or goal.shape[0] != batch or goal.shape[1] != dim:
        raise CapeInputError(f"goal tokens must be (B, {name}) = {(batch, dim)} for space={cfg.space!r}, "
                             f"got {tuple(goal.shape)}; make them with goal_tokens(model, ctx, space)", "goal")
    if warm_start is not None:
        _check_warm_start(warm_start, (batch, horizon, model.config.action_dim))
    if seeds is not None and len(seeds) != batch:
        raise CapeInputError(f"seeds: {len(seeds)} given for {batch} problems", "seed")


def check_prefix(prefix: torch.Tensor, batch: int, action_dim: int, room: int) -> None:
    """prefix (B, P, A): 1 <= P <= room (the space's horizon less the plan's H), finite."""
    if prefix.dim() != 3 or prefix.shape[0] != batch or prefix.shape[2] != action_dim or prefix.shape[1] < 1:
        raise CapeInputError(f"prefix must be (B, P, A) with B={batch}, P >= 1, A={action_dim}, got "
                             f"{tuple(prefix.shape)}", "prefix")
    if prefix.shape[1] > room:
        raise CapeInputError(f"prefix has {prefix.shape[1]} actions, but only {room} fit before the plan: the "
                             "prefix and the horizon together must stay within the model's horizon in the space "
                             "(fix: a shorter prefix or horizon; /v1/info `space_horizons`)", "prefix")
    if not torch.isfinite(prefix).all():
        raise CapeInputError("prefix contains NaN or Inf", "prefix")


def _check_warm_start(warm_start: torch.Tensor, shape: tuple[int, int, int]) -> None:
    if tuple(warm_start.shape) != shape:
        raise CapeInputError(f"warm_start must be (B, H, A) = {shape}, got {tuple(warm_start.shape)}",
                             "warm_start")
    if not torch.isfinite(warm_start).all():
        raise CapeInputError("warm_start contains NaN or Inf", "warm_start")
