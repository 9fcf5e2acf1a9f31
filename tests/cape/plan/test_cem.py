"""CEM (paper Algorithm 1): convergence on a known convex cost, the refit, lockstep, bounds, seeds, errors."""

from __future__ import annotations

import pytest
import torch

from cape import CapeConfig, CapeModel, Context
from cape.errors import CapeInputError
from cape.plan.cem import (
    DEFAULTS,
    Bounds,
    CEMConfig,
    candidate_costs,
    cem_loop,
    goal_tokens,
    plan,
    plan_images,
    refit,
    select_elites,
)

TINY = CapeConfig.preset("tiny")  # horizon 4, action_dim 2, proj_dim 16


def _images(b: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, 16, 16, 3), dtype=torch.uint8, generator=g)


@pytest.fixture(scope="module")
def model() -> CapeModel:
    torch.manual_seed(0)
    return CapeModel(TINY).eval()


@pytest.fixture(scope="module")
def problems(model) -> tuple[Context, torch.Tensor]:
    """Eight (image, goal) problems: contexts and goal tokens in the default cost space."""
    with torch.no_grad():
        return model.context(_images(8, 1)), goal_tokens(model, model.context(_images(8, 2)), DEFAULTS.space)


def _quadratic(target: torch.Tensor):
    """A convex cost with its minimum at `target` (B, H, A), in normalised units."""
    return lambda cand: ((cand - target[:, None]) ** 2).sum(dim=(-1, -2))


# --- the optimiser ---------------------------------------------------------------------------------------


def test_finds_minimum_of_convex_cost(model, problems):
    ctx, goal = problems
    target = torch.rand(8, 3, 2, generator=torch.Generator().manual_seed(3)) * 2 - 1
    cfg = CEMConfig(horizon=3, samples=300, elites=10, iterations=30)
    actions, info = plan(model, ctx, goal, cfg, seeds=list(range(8)), cost_fn=_quadratic(target))
    assert torch.allclose(actions, target, atol=0.02)
    assert (info.cost < 1e-3).all()
    assert (info.std < 0.05).all()  # the distribution has collapsed onto the minimum


def test_minimum_is_found_in_normalised_space_and_returned_raw(problems):
    torch.manual_seed(0)
    m = CapeModel(TINY).eval()
    m.set_action_stats(torch.tensor([10.0, -5.0]), torch.tensor([20.0, 2.0]))
    ctx, goal = problems
    target = torch.full((8, 2, 2), 0.5)
    actions, info = plan(m, ctx, goal, CEMConfig(horizon=2, iterations=25), seeds=[0] * 8,
                         cost_fn=_quadratic(target))
    assert torch.allclose(info.mean, target, atol=0.02)
    assert torch.allclose(actions, target * torch.tensor([20.0, 2.0]) + torch.tensor([10.0, -5.0]), atol=0.4)


def test_elites_and_refit_hand_computed():
    cand = torch.tensor([3.0, 1.0, 4.0, 2.0, 0.0]).view(1, 5, 1, 1)
    cost = torch.tensor([[0.3, 0.1, 0.4, 0.2, 0.9]])
    elites, best = select_elites(cand, cost, 3)
    assert elites.flatten().tolist() == [1.0, 2.0, 3.0]  # lowest cost first
    assert best.tolist() == pytest.approx([0.1])
    mu, sigma = refit(elites)
    assert mu.item() == pytest.approx(2.0)
    assert sigma.item() == pytest.approx(1.0)  # sqrt(((1-2)^2 + 0 + (3-2)^2) / (K - 1 = 2))


def test_one_iteration_matches_hand_computation(model, problems):
    """J = 1 from mu = 0, sigma = 1: the candidates are the seed's noise; refit its K lowest by hand."""
    ctx, goal = problems
    ctx1, goal1 = ctx.select(slice(0, 1)), goal[:1]
    noise = torch.randn(6, 2, 2, generator=torch.Generator().manual_seed(42))
    cost = noise.sum(dim=(-1, -2))  # cost = sum of every action entry
    keep = noise[cost.argsort()[:3]]
    cfg = CEMConfig(horizon=2, samples=6, elites=3, iterations=1)
    _, info = plan(model, ctx1, goal1, cfg, seeds=[42], cost_fn=lambda c: c.sum(dim=(-1, -2)))
    assert torch.allclose(info.mean[0], keep.mean(0), atol=1e-6)
    assert torch.allclose(info.std[0], keep.std(0, unbiased=True), atol=1e-6)
    assert info.costs[0, 0].item() == pytest.approx(cost.min().item(), abs=1e-5)


# --- the model in the loop -------------------------------------------------------------------------------


def test_lockstep_equals_separate_plans(model, problems):
    ctx, goal = problems
    cfg = CEMConfig(horizon=3, samples=64, elites=8, iterations=4)
    seeds = [11 * i + 1 for i in range(8)]
    batched, binfo = plan(model, ctx, goal, cfg, seeds=seeds)
    for b in range(8):
        alone, info = plan(model, ctx.select(slice(b, b + 1)), goal[b:b + 1], cfg, seeds=[seeds[b]])
        assert torch.allclose(batched[b], alone[0], atol=1e-5), b
        assert torch.allclose(binfo.costs[b], info.costs[0], atol=1e-5)


@pytest.mark.parametrize("cost", ["final", "all"])
def test_bounds_never_violated(problems, cost):
    torch.manual_seed(0)
    m = CapeModel(TINY).eval()
    m.set_action_stats(torch.tensor([3.0, -1.0]), torch.tensor([30.0, 5.0]))
    ctx, goal = problems
    bounds = Bounds([-10.0, -2.0], [25.0, 0.5])
    seen: list[torch.Tensor] = []

    def push_up(cand: torch.Tensor) -> torch.Tensor:  # drives the mean into the upper bound
        seen.append(m.denormalize_actions(cand))
        return -cand.sum(dim=(-1, -2))

    actions, info = plan(m, ctx, goal, CEMConfig(horizon=4, samples=50, elites=5, iterations=5, cost=cost),
                         bounds=bounds, seeds=list(range(8)), cost_fn=push_up,
                         warm_start=torch.full((8, 4, 2), 50.0))  # far outside: clipped from the start
    for raw in [*seen, actions, info.plan]:
        assert (raw >= bounds.low - 1e-4).all() and (raw <= bounds.high + 1e-4).all()
    assert (actions >= bounds.low).all() and (actions <= bounds.high).all()  # exact after the final clip
    assert torch.allclose(actions, bounds.high.expand_as(actions), atol=1e-3)


def test_bounds_with_the_real_cost(model, problems):
    ctx, goal = problems
    bounds = Bounds.symmetric(0.3, 2)
    actions, _ = plan(model, ctx, goal, CEMConfig(horizon=2, samples=40, elites=4, iterations=3),
                      bounds=bounds, seeds=list(range(8)))
    assert actions.abs().max() <= 0.3


def test_reproducible_with_seed(model, problems):
    ctx, goal = problems
    cfg = CEMConfig(horizon=4, samples=50, elites=5, iterations=3, steps=2)
    a1, i1 = plan(model, ctx, goal, cfg, seeds=[7] * 8)
    a2, i2 = plan(model, ctx, goal, cfg, seeds=[7] * 8)
    a3, _ = plan(model, ctx, goal, cfg, seeds=[8] * 8)
    assert a1.shape == (8, 2, 2) and i1.plan.shape == (8, 4, 2)
    assert torch.equal(a1, a2) and torch.equal(i1.costs, i2.costs)
    assert not torch.equal(a1, a3)


def test_unseeded_plan_records_its_seeds_and_leaves_global_rng_alone(model, problems):
    ctx, goal = problems
    cfg = CEMConfig(horizon=2, samples=20, elites=4, iterations=2)
    state = torch.get_rng_state()
    actions, info = plan(model, ctx, goal, cfg)
    assert torch.equal(state, torch.get_rng_state())
    assert len(info.seeds) == 8
    again, _ = plan(model, ctx, goal, cfg, seeds=info.seeds)
    assert torch.equal(actions, again)


def test_info_fields_and_plan_images(model):
    cfg = CEMConfig(horizon=3, samples=32, elites=4, iterations=3, cost="all")
    actions, info = plan_images(model, _images(2, 5), _images(2, 6), cfg, seeds=[0, 1])
    assert actions.shape == (2, 3, 2) and torch.isfinite(actions).all()
    assert info.costs.shape == (2, 3) and info.cost.shape == (2,)
    assert info.mean.shape == info.std.shape == (2, 3, 2)
    assert {"plan", "encode"} <= set(info.timing_ms)
    assert ((info.cost >= 0) & (info.cost <= 2)).all()


def test_warm_start_is_the_initial_mean(model, problems):
    ctx, goal = problems
    warm = torch.full((8, 2, 2), 0.7)
    cfg = CEMConfig(horizon=2, samples=20, elites=4, iterations=1, init_std=1e-4)
    _, info = plan(model, ctx, goal, cfg, warm_start=warm, seeds=list(range(8)))
    assert torch.allclose(info.mean, warm, atol=1e-3)


# --- a prefix: actions the robot executes before the plan starts ------------------------------------------


def test_a_prefixed_plan_is_the_suffix_of_a_plan_forced_to_start_with_the_prefix(model, problems):
    """Same seeds: planning H steps after a prefix P equals planning P + H steps with the first P held at the
    prefix (no spread), and every candidate the cost sees begins with the prefix."""
    ctx, goal = problems
    prefix = torch.rand(8, 2, 2, generator=torch.Generator().manual_seed(4)) - 0.5
    cfg = CEMConfig(horizon=2, samples=24, elites=4, iterations=3)
    seen: list[torch.Tensor] = []

    def cost(cand: torch.Tensor) -> torch.Tensor:
        seen.append(cand)
        return candidate_costs(model, ctx, goal, cand, CEMConfig(horizon=4))

    actions, info = plan(model, ctx, goal, cfg, seeds=list(range(8)), prefix=prefix, cost_fn=cost)
    assert actions.shape == (8, 2, 2) and info.mean.shape == (8, 2, 2)
    assert all(c.shape[2] == 4 and torch.equal(c[:, :, :2], prefix[:, None].expand_as(c[:, :, :2])) for c in seen)
    forced_mu = torch.cat([prefix, torch.zeros(8, 2, 2)], 1)
    forced_sigma = torch.cat([torch.zeros(8, 2, 2), torch.ones(8, 2, 2)], 1)
    mu, _, _ = cem_loop(cost, forced_mu, CEMConfig(horizon=4, samples=24, elites=4, iterations=3),
                        list(range(8)), (torch.full((2,), -torch.inf), torch.full((2,), torch.inf)), forced_sigma)
    assert torch.equal(info.mean, mu[:, 2:])
    assert torch.allclose(info.plan, model.denormalize_actions(mu[:, 2:]))


def test_a_prefix_changes_the_plan_as_the_predicted_start_moves(model, problems):
    ctx, goal = problems
    cfg = CEMConfig(horizon=2, samples=24, elites=4, iterations=2)
    plain, _ = plan(model, ctx, goal, cfg, seeds=list(range(8)))
    again, _ = plan(model, ctx, goal, cfg, seeds=list(range(8)))
    moved, _ = plan(model, ctx, goal, cfg, seeds=list(range(8)), prefix=torch.full((8, 2, 2), 1.5))
    assert torch.equal(plain, again) and not torch.equal(plain, moved)


@pytest.mark.parametrize(("prefix", "match"), [
    (torch.zeros(8, 3, 2), "only 2 fit"),  # P + H = 5 > the tiny model's 4
    (torch.zeros(8, 1, 3), "A=2"),
    (torch.zeros(8, 0, 2), "P >= 1"),
    (torch.full((8, 1, 2), float("nan")), "NaN"),
])
def test_bad_prefixes_rejected(model, problems, prefix, match):
    ctx, goal = problems
    with pytest.raises(CapeInputError, match=match) as exc:
        plan(model, ctx, goal, CEMConfig(horizon=2, samples=10, elites=2, iterations=1), prefix=prefix)
    assert _field(exc) == "prefix"


def test_a_prefix_outside_the_bounds_is_rejected(model, problems):
    ctx, goal = problems
    bounds = Bounds(model.action_mean - 1.0, model.action_mean + 1.0)
    with pytest.raises(CapeInputError, match="outside the bounds") as exc:
        plan(model, ctx, goal, CEMConfig(horizon=2, samples=10, elites=2, iterations=1), bounds=bounds,
             prefix=model.normalize_actions(model.action_mean + 2.0).expand(8, 1, 2))
    assert _field(exc) == "prefix"


# --- bad arguments ---------------------------------------------------------------------------------------


def _field(exc: pytest.ExceptionInfo) -> str | None:
    return exc.value.field


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"samples": 5, "elites": 10}, "elites"),
    ({"elites": 1}, "elites"),
    ({"horizon": 0}, "horizon"),
    ({"steps": 6, "horizon": 5}, "steps"),
    ({"cost": "mean"}, "cost"),
    ({"init_std": 0.0}, "init_std"),
    ({"space": "voxels"}, "space"),
])
def test_bad_config_rejected(kwargs, field):
    with pytest.raises(CapeInputError) as exc:
        CEMConfig(**kwargs)
    assert _field(exc) == field


def test_horizon_above_models_rejected(model, problems):
    ctx, goal = problems
    with pytest.raises(CapeInputError, match="max horizon") as exc:
        plan(model, ctx, goal, CEMConfig(horizon=TINY.horizon + 1))
    assert _field(exc) == "horizon"


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"warm_start": torch.zeros(8, 2, 3)}, "warm_start"),  # wrong action dim
    ({"warm_start": torch.zeros(8, 3, 2)}, "warm_start"),  # wrong horizon
    ({"warm_start": torch.full((8, 2, 2), float("nan"))}, "warm_start"),
    ({"bounds": Bounds([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0])}, "bounds"),  # wrong action dim
    ({"seeds": [1, 2]}, "seed"),
])
def test_bad_plan_arguments_rejected(model, problems, kwargs, field):
    ctx, goal = problems
    with pytest.raises(CapeInputError) as exc:
        plan(model, ctx, goal, CEMConfig(horizon=2, samples=10, elites=2, iterations=1), **kwargs)
    assert _field(exc) == field


def test_bad_goal_rejected(model, problems):
    ctx, goal = problems
    with pytest.raises(CapeInputError) as exc:
        plan(model, ctx, goal[:, :5], CEMConfig(horizon=2, samples=10, elites=2, iterations=1))
    assert _field(exc) == "goal"


@pytest.mark.parametrize(("low", "high", "match"), [
    ([0.0, 1.0], [1.0, 0.5], "low\\[1\\]"),
    ([0.0], [1.0, 1.0], "matching"),
    ([0.0, float("inf")], [1.0, 1.0], "NaN or Inf"),
])
def test_bad_bounds_rejected(low, high, match):
    with pytest.raises(CapeInputError, match=match) as exc:
        Bounds(low, high)
    assert _field(exc) == "bounds"


# --- the cost space -----------------------------------------------------------------------------------


@pytest.mark.parametrize("cost", ["final", "all"])
def test_latent_cost_is_the_cosine_before_the_projection_head(model, cost):
    with torch.no_grad():
        ctx, goal_ctx = model.context(_images(2, 3)), model.context(_images(2, 4))
        goal = goal_tokens(model, goal_ctx, "latent")
        cand = torch.randn(2, 7, 3, 2, generator=torch.Generator().manual_seed(0))
        got = candidate_costs(model, ctx, goal, cand, CEMConfig(horizon=3, cost=cost, space="latent"))
        z, zg = model.predict(ctx, cand), model.encode_state(goal_ctx)  # (2, 7, 3, d), (2, d)
        cos = torch.nn.functional.cosine_similarity(z, zg[:, None, None], dim=-1)  # (2, 7, 3)
        want = 1 - (cos[..., -1] if cost == "final" else cos.mean(-1))
        projected = candidate_costs(model, ctx, goal_tokens(model, goal_ctx, "projected"), cand,
                                    CEMConfig(horizon=3, cost=cost, space="projected"))
    assert goal.shape == (2, TINY.d_model)
    assert torch.allclose(got, want, atol=1e-5)
    assert not torch.allclose(got, projected, atol=1e-3)  # a different cost, not the paper's under another name


def test_latent_plan_and_a_goal_from_the_other_space_rejected(model, problems):
    ctx, _ = problems
    with torch.no_grad():
        goal_ctx = model.context(_images(8, 2))
    cfg = CEMConfig(horizon=2, samples=20, elites=4, iterations=2, space="latent")
    actions, info = plan(model, ctx, goal_tokens(model, goal_ctx, "latent"), cfg, seeds=list(range(8)))
    assert actions.shape == (8, 2, 2) and torch.isfinite(info.costs).all()
    with pytest.raises(CapeInputError, match="space='latent'") as exc:
        plan(model, ctx, goal_tokens(model, goal_ctx, "projected"), cfg)  # projected tokens (B, p) for a latent plan
    assert _field(exc) == "goal"


def test_plan_with_a_bf16_model(model):
    import copy

    m = copy.deepcopy(model).cast(torch.bfloat16)
    with torch.no_grad():
        ctx, goal = m.context(_images(2, 1)), goal_tokens(m, m.context(_images(2, 2)), "latent")
    bounds = Bounds([-0.5, -0.5], [0.5, 0.5])
    cfg = CEMConfig(horizon=3, samples=32, elites=4, iterations=3, space="latent")
    actions, info = plan(m, ctx, goal, cfg, bounds=bounds, seeds=[0, 1])
    assert actions.dtype == info.cost.dtype == info.mean.dtype == torch.float32  # the refit stays fp32
    assert (actions >= bounds.low).all() and (actions <= bounds.high).all() and torch.isfinite(info.costs).all()
    again, _ = plan(m, ctx, goal, cfg, bounds=bounds, seeds=[0, 1])
    assert torch.equal(actions, again)
