"""Planning over CAPE's predictions: the batched Cross-Entropy Method (`cape.plan.cem`)."""

from cape.plan.cem import Bounds, CEMConfig, PlanInfo, candidate_costs, default_bounds, goal_tokens, plan, plan_images

__all__ = ["Bounds", "CEMConfig", "PlanInfo", "candidate_costs", "default_bounds", "goal_tokens", "plan", "plan_images"]
