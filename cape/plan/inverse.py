"""The inverse planner: the inverse dynamics head's proposal (cape.inverse) from the current frame to the goal.

No search: one pass of the head over (s_t, s_goal, h) gives the h actions it learnt lead there (a
goal-conditioned policy read from the world model's own state tokens, and its keypoints where it has them:
`CapeModel.plan_state`). The model's latent cost of the
proposal comes back in the `PlanInfo`, so an answer says how far the decoder expects it to get.

    >>> actions, info = plan_inverse(model, ctx, goal_ctx, steps=5)                     # doctest: +SKIP
    >>> actions, info = plan_inverse_images(model, frames, goal_frames, steps=5)         # doctest: +SKIP
"""

from __future__ import annotations

import time

import torch

from cape.bounds import Bounds
from cape.config import CapeConfig
from cape.errors import CapeInputError
from cape.model import CapeModel, Context
from cape.plan.cem import DEFAULTS, CEMConfig, PlanInfo, candidate_costs, default_bounds, goal_tokens

__all__ = ["model_default_planner", "model_planners", "plan_inverse", "plan_inverse_images"]


def model_planners(config: CapeConfig) -> tuple[str, ...]:
    """The planners (cape_client.wire.PLANNER_NAMES) this model can run: CEM always, "inverse" with an inverse head."""
    return ("cem", "inverse") if config.inverse_hidden else ("cem",)


def model_default_planner(config: CapeConfig) -> str:
    """The planner a plan of this model uses when none is named: "inverse" for a model with an inverse head and
    no dynamics head of either kind (from pixels alone it plans better than CEM in the latent space; with a
    dynamics head, CEM in its space plans as well or better: docs/evaluation.md), else "cem"."""
    searched = config.dynamics_frame or config.keypoint_dynamics_hidden
    return "inverse" if config.inverse_hidden and not searched else "cem"


@torch.no_grad()
def plan_inverse(model: CapeModel, ctx: Context, goal: Context, steps: int, *,
                 bounds: Bounds | None = None) -> tuple[torch.Tensor, PlanInfo]:
    """ctx, goal: Contexts of B current and B goal images (`model.context`); steps: h, the actions to reach the
    goal in (1..the model's horizon). bounds: raw-unit limits; None = the model's recorded action range. Returns
    actions (B, h, A) raw, and a PlanInfo (std 0: nothing sampled)."""
    t0, H = time.perf_counter(), model.config.horizon
    if not 1 <= steps <= H:
        raise CapeInputError(f"steps={steps}: the inverse head plans 1 to {H} steps (its horizon)", "horizon")
    if goal.batch != ctx.batch:
        raise CapeInputError(f"{goal.batch} goal images for {ctx.batch} current images: give one goal each", "goal")
    z, target = model.plan_state(ctx), model.plan_state(goal)
    if not torch.isfinite(target).all():
        raise CapeInputError("the goal's state tokens contain NaN or Inf", "goal")
    h = torch.full((ctx.batch,), steps, dtype=torch.long, device=z.device)
    raw = model.denormalize_actions(model.propose(z, target, h)[:, :steps].float())
    bounds = bounds if bounds is not None else default_bounds(model)
    if bounds is not None:
        raw = torch.clamp(raw, bounds.low.to(raw.device), bounds.high.to(raw.device))
    mean = model.normalize_actions(raw)
    cfg = CEMConfig(horizon=steps, space=DEFAULTS.space)
    cost = candidate_costs(model, ctx, goal_tokens(model, goal, cfg.space), mean[:, None], cfg)[:, 0]
    info = PlanInfo(plan=raw, mean=mean, std=torch.zeros_like(mean), cost=cost, costs=cost[:, None],
                    timing_ms={"plan": 1000 * (time.perf_counter() - t0)})
    return raw, info


@torch.no_grad()
def plan_inverse_images(model: CapeModel, images: torch.Tensor, goals: torch.Tensor, steps: int, *,
                        bounds: Bounds | None = None) -> tuple[torch.Tensor, PlanInfo]:
    """images, goals: (B, h, w, 3) uint8 camera frames -> `plan_inverse` (encoding time in info.timing_ms), as
    `cape.plan.cem.plan_images` is to `plan`."""
    t0 = time.perf_counter()
    ctx, goal = model.context(images), model.context(goals)
    encode_ms = 1000 * (time.perf_counter() - t0)
    actions, info = plan_inverse(model, ctx, goal, steps, bounds=bounds)
    info.timing_ms["encode"] = encode_ms
    return actions, info
