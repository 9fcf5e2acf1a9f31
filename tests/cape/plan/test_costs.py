"""The registry of cost modes and spaces: one entry per name, read by the planner, the CLI and the wire."""

from __future__ import annotations

from typing import get_args

import numpy as np
import pytest
import torch
from cape_client import wire

from cape import CapeConfig, CapeModel
from cape.cli import build_parser
from cape.errors import CapeInputError
from cape.plan import costs
from cape.plan.cem import DEFAULTS, CEMConfig, candidate_costs, default_elites, goal_tokens, model_default_space

TINY = CapeConfig.preset("tiny")


@pytest.fixture(scope="module")
def model() -> CapeModel:
    torch.manual_seed(0)
    return CapeModel(TINY).eval()


def _images(b: int, seed: int) -> torch.Tensor:
    return torch.randint(0, 256, (b, 16, 16, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_the_wire_serves_exactly_the_registered_names() -> None:
    assert set(get_args(wire.CostMode)) == set(costs.COST_MODES) == {"final", "all"}
    assert set(get_args(wire.CostSpace)) == set(costs.COST_SPACES) == {"projected", "latent", "state", "dynamics",
                                                                       "keypoints", "pixels"}


def test_a_boundary_naming_other_costs_is_refused() -> None:
    costs.check_declared("wire", ("final", "all"), costs.COST_MODES)
    with pytest.raises(RuntimeError, match=r"declares \['all', 'final', 'mean'\]"):
        costs.check_declared("wire", ("final", "all", "mean"), costs.COST_MODES)


def test_a_model_with_a_dynamics_head_plans_there_unless_told_otherwise() -> None:
    with_head = TINY.replace(state_features=("x", "y"), dynamics_frame="residual", dynamics_state=("x", "y"))
    assert model_default_space(with_head) == "dynamics" and model_default_space(TINY) == DEFAULTS.space


def test_the_defaults_are_the_config_fields_and_k_fits_a_small_n() -> None:
    assert (DEFAULTS.samples, DEFAULTS.elites, DEFAULTS.iterations, DEFAULTS.space) == (300, 10, 15, "latent")
    assert default_elites(4) == 4 and default_elites(300) == DEFAULTS.elites and default_elites(50, 20) == 20


@pytest.mark.parametrize("argv", [["plan", "a.png", "b.png"], ["eval", "actions"], ["eval", "mpc"],
                                  ["eval", "ranking"], ["bench", "serve"]])
def test_cli_defaults_and_choices_come_from_the_config_and_the_registry(argv: list[str]) -> None:
    args = build_parser().parse_args(argv)
    for name in ("samples", "iterations", "cost"):
        if hasattr(args, name):
            assert getattr(args, name) == getattr(DEFAULTS, name), name
    assert getattr(args, "space", None) is None  # unset: the model's own (model_default_space)
    for option, registry in (("--cost", costs.COST_MODES), ("--space", costs.COST_SPACES)):
        for action in (a for a in _subparser(argv)._actions if option in a.option_strings):
            assert list(action.choices) == list(registry), option


def _subparser(argv: list[str]):
    parser = build_parser()
    for word in argv:
        choices = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
        parser = choices[word]
        if not any(a.__class__.__name__ == "_SubParsersAction" for a in parser._actions):
            return parser
    return parser


@pytest.fixture
def first_step() -> object:
    """A mode "first" (the cost of the first predicted step), registered for one test."""
    yield costs.cost_mode("first")(lambda dist: dist[..., 0])
    del costs.COST_MODES["first"]


def test_a_new_mode_is_one_registered_function(model: CapeModel, first_step: object) -> None:
    with pytest.raises(CapeInputError, match="expected one of") as exc:
        CEMConfig(cost="second")
    assert exc.value.field == "cost"
    with torch.no_grad():
        ctx, goal_ctx = model.context(_images(2, 3)), model.context(_images(2, 4))
        goal = goal_tokens(model, goal_ctx, "latent")
        cand = torch.randn(2, 5, 3, 2, generator=torch.Generator().manual_seed(0))
        got = candidate_costs(model, ctx, goal, cand, CEMConfig(horizon=3, cost="first"))
        z = torch.nn.functional.normalize(model.predict(ctx, cand)[:, :, 0], dim=-1)
        zg = torch.nn.functional.normalize(model.encode_state(goal_ctx), dim=-1)
    assert torch.allclose(got, 1 - (z * zg[:, None]).sum(-1), atol=1e-5)
    with pytest.raises(ValueError, match="registered already"):
        costs.cost_mode("first")(lambda dist: dist[..., 0])


def test_modes_reduce_numpy_distances_as_the_oracle_does() -> None:
    d = [0.5, 0.25, 2.0]
    assert float(costs.COST_MODES["final"].reduce(np.asarray(d))) == 2.0
    assert float(costs.COST_MODES["all"].reduce(np.asarray(d))) == float(np.mean(d))


def test_state_space_needs_a_state_head(model: CapeModel) -> None:
    assert costs.model_spaces(model) == ("projected", "latent")
    with pytest.raises(CapeInputError, match="no state head"):
        goal_tokens(model, model.context(_images(1, 0)), "state")
