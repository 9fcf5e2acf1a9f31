"""Planning over CAPE's predictions: the batched Cross-Entropy Method (`cape.plan.cem`) and what it minimises
(`cape.plan.costs`, the registry of cost modes and spaces)."""

from cape.plan.cem import (
    COST_MODES,
    COST_SPACES,
    DEFAULTS,
    Bounds,
    CEMConfig,
    PlanInfo,
    candidate_costs,
    default_bounds,
    default_elites,
    goal_tokens,
    plan,
    plan_images,
)

__all__ = ["COST_MODES", "COST_SPACES", "DEFAULTS", "Bounds", "CEMConfig", "PlanInfo", "candidate_costs",
           "default_bounds", "default_elites", "goal_tokens", "plan", "plan_images"]
