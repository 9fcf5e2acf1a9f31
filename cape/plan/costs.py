"""What CEM minimises: the registry of cost modes and cost spaces, one entry per name.

A candidate's cost is a distance to the goal token, measured in a cost SPACE at the predicted steps and
reduced over them by a cost MODE:

- modes (`COST_MODES`): "final", the last predicted step (the paper's); "all", the mean over every step.
- spaces (`COST_SPACES`): "projected", 1 - cos in the projection head's space g(z) (the paper's); "latent",
  1 - cos of the decoder's outputs z before g; "state", the weighted squared distance of the state head's
  standardised features (models trained with --state-weight); "dynamics", the state read from the current
  frame rolled out by the dynamics head (cape.dynamics; models fitted with `cape fit-dynamics`), against the
  goal frame's state, by the head's frame's distance; "keypoints", the keypoint net's points of the current
  frame rolled out by the keypoint dynamics head against the goal frame's points, their mean squared distance
  (models fitted with `cape fit-keypoints` and `cape fit-dynamics --keypoints`); "pixels", the mean squared
  error of the frames the frame decoder redraws from the predictions and from the goal's token (models trained
  with --recon-weight).

Every consumer takes its choices from these registries: `CEMConfig`'s checks, the CLI choices, the
evaluations and the server (whose wire names, `cape_client.wire.CostMode`/`CostSpace`, are checked against
them when the service is imported: the torch-free client cannot import cape). A new cost is one
`@cost_mode` function here, or one `register_space` call, plus its name on the wire to serve it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Protocol

import torch

from cape.config import COLOUR_CHANNELS, CapeConfig
from cape.dynamics import MAX_ROLLOUT
from cape.errors import CapeInputError
from cape.model import CapeModel, Context, keypoint_state_names
from cape.state import cost_weights


class CostChoice(Protocol):
    """What a cost needs of the plan's config (`cape.plan.cem.CEMConfig` is one): its mode and its space."""

    @property
    def cost(self) -> str: ...

    @property
    def space(self) -> str: ...


__all__ = ["COST_MODES", "COST_SPACES", "CostChoice", "CostMetric", "CostReduction", "candidate_costs",
           "check_declared", "cost_mode", "goal_tokens", "model_spaces", "register_space", "space_distance",
           "space_horizon", "space_width", "state_tokens"]


@dataclass(frozen=True)
class CostReduction:
    """A cost mode: how the per-step distances of a candidate become its cost."""

    # (..., S) distances at the predicted steps -> (...); written with indexing and methods that numpy arrays
    # share, as the oracle (cape.eval.policies) reduces its simulated distances with it too
    reduce: Callable[[torch.Tensor], torch.Tensor]
    final_only: bool = False  # reads the last step alone: the planner predicts just it (a cheaper pass)


@dataclass(frozen=True)
class CostMetric:
    """A cost space: where predictions and goals are compared."""

    points: Callable[[CapeModel, torch.Tensor], torch.Tensor]  # decoder outputs z (..., d) -> points (..., D)
    distance: Callable[[CapeModel, torch.Tensor, torch.Tensor], torch.Tensor]  # points, goal -> (...)
    width: Callable[[CapeConfig], tuple[int, str]]  # D, and its name for error messages
    available: Callable[[CapeConfig], bool] = lambda cfg: True  # can a model of this config plan in it?
    # (model, ctx, normalised candidates (B, N, H, A)) -> points after every step (B, N, H, D), for a space
    # whose predictions do not come from the decoder; None: `points` of the decoder's predicted tokens
    predict: Callable[[CapeModel, Context, torch.Tensor], torch.Tensor] | None = None
    # the longest plan it can score: the decoder's horizon, unless `predict` rolls out further
    max_horizon: Callable[[CapeConfig], int] = lambda cfg: cfg.horizon
    # (model, goal contexts) -> goal points (B, D), for a space whose points are not read from the state token;
    # None: `points` of the goal's state token
    goal: Callable[[CapeModel, Context], torch.Tensor] | None = None


COST_MODES: dict[str, CostReduction] = {}  # in registration order, which the CLI choices keep
COST_SPACES: dict[str, CostMetric] = {}


def cost_mode(name: str, *, final_only: bool = False) -> Callable[[Callable], Callable]:
    """Register the decorated reduction (..., S) -> (...) as cost mode `name`."""
    def register(reduce: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[torch.Tensor], torch.Tensor]:
        _add(COST_MODES, "cost mode", name, CostReduction(reduce, final_only))
        return reduce
    return register


def register_space(name: str, metric: CostMetric) -> None:
    """Register `metric` as cost space `name`."""
    _add(COST_SPACES, "cost space", name, metric)


def _add(registry: dict, kind: str, name: str, entry: object) -> None:
    if name in registry:
        raise ValueError(f"{kind} {name!r} is registered already: pick another name")
    registry[name] = entry


@cost_mode("final", final_only=True)
def _final_step(dist: torch.Tensor) -> torch.Tensor:
    return dist[..., -1]


@cost_mode("all")
def _every_step(dist: torch.Tensor) -> torch.Tensor:
    return dist.mean(-1)


def _cosine(model: CapeModel, u: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """1 - cos of unit vectors."""
    return 1.0 - (u * goal).sum(-1)


def _weighted_state(model: CapeModel, u: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Squared error of the standardised features, weighted by `cape.state.cost_weights`."""
    weights = torch.tensor(cost_weights(model.config.state_features), dtype=u.dtype, device=u.device)
    return (((u - goal) ** 2) * weights).sum(-1)


register_space("projected", CostMetric(lambda m, z: m.project(z), _cosine, lambda c: (c.proj_dim, "proj_dim")))
register_space("latent", CostMetric(lambda m, z: torch.nn.functional.normalize(z, dim=-1), _cosine,
                                    lambda c: (c.d_model, "d")))
register_space("state", CostMetric(lambda m, z: m.read_state(z), _weighted_state,
                                   lambda c: (len(c.state_features), "state features"),
                                   available=lambda c: bool(c.state_features)))
register_space("dynamics", CostMetric(lambda m, z: m.read_pose(z), lambda m, s, g: m.dynamics.distance(s, g),
                                      lambda c: (len(c.dynamics_state), "dynamics state"),
                                      available=lambda c: bool(c.dynamics_frame),
                                      predict=lambda m, ctx, cand: m.predict_pose(ctx, cand),
                                      max_horizon=lambda c: MAX_ROLLOUT))

def _token_free(model: CapeModel, z: torch.Tensor) -> torch.Tensor:
    raise CapeInputError("the keypoints space reads its points from images, not from tokens: plan from a context "
                         "(`model.context(images)`)", "space")


# the keypoint net's points (image units) of the current frame, rolled out by the keypoint dynamics head, against
# the goal frame's points: the mean squared distance, so the points that do not move (on the fixed scene) cost
# nothing and every point that moves counts alike; with `keypoint_with_state`, the robot's standardised state too
register_space("keypoints", CostMetric(_token_free, lambda m, s, g: ((s - g) ** 2).mean(-1),
                                       lambda c: (len(keypoint_state_names(c)), "keypoint state"),
                                       available=lambda c: bool(c.keypoint_dynamics_hidden),
                                       predict=lambda m, ctx, cand: m.predict_keypoints(ctx, cand),
                                       max_horizon=lambda c: MAX_ROLLOUT,
                                       goal=lambda m, goal_ctx: m.keypoint_state(goal_ctx)))

# the colour channels alone: a decoder that also draws the oriented-gradient map (`recon_orient`) plans the same way
register_space("pixels", CostMetric(lambda m, z: m.reconstruct(z)[..., :COLOUR_CHANNELS, :, :].flatten(-3),
                                    lambda m, x, g: ((x - g) ** 2).mean(-1),
                                    lambda c: (COLOUR_CHANNELS * c.recon_size ** 2, "3 x recon_size^2 pixels"),
                                    available=lambda c: bool(c.recon_size)))


def check_name(kind: str, name: str, registry: Mapping[str, object]) -> None:
    """CapeInputError(kind) unless `name` is registered, naming the choices."""
    if name not in registry:
        raise CapeInputError(f"{kind}={name!r}: expected one of {tuple(registry)}", kind)


def check_declared(where: str, declared: Iterable[str], registry: Mapping[str, object]) -> None:
    """A boundary that lists the names itself (the wire's Literal types) must list exactly the registered ones."""
    names = tuple(declared)
    if set(names) != set(registry):
        raise RuntimeError(f"{where} declares {sorted(names)}, cape.plan.costs registers {sorted(registry)}: "
                           "a cost is served once its name is on the wire and its function registered")


def goal_tokens(model: CapeModel, goal_ctx: Context, space: str) -> torch.Tensor:
    """Goal contexts -> empty-action goal tokens as unit vectors: u_g = g(z_g) (B, p), or z_g / |z_g| (B, d).

    `space` is required, and must be the plan's `CEMConfig.space`: where proj_dim == d (the demo and paper
    presets) a goal from the other space has the right shape and cannot be caught by `plan`.
    """
    check_name("space", space, COST_SPACES)
    metric = COST_SPACES[space]
    return metric.goal(model, goal_ctx) if metric.goal else metric.points(model, model.encode_state(goal_ctx))


def state_tokens(model: CapeModel, z: torch.Tensor, space: str) -> torch.Tensor:
    """Decoder outputs z (..., d) -> points of the cost space: unit vectors g(z) (..., p) or z / |z| (..., d),
    or the state head's standardised features (..., F)."""
    check_name("space", space, COST_SPACES)
    return COST_SPACES[space].points(model, z)


def space_distance(model: CapeModel, u: torch.Tensor, goal: torch.Tensor, space: str) -> torch.Tensor:
    """u (..., D) and goal broadcastable -> (...): the distance of `space`."""
    return COST_SPACES[space].distance(model, u, goal)


def model_spaces(model: CapeModel) -> tuple[str, ...]:
    """The cost spaces `model` can plan in: "state" needs a state head."""
    return tuple(name for name, metric in COST_SPACES.items() if metric.available(model.config))


def space_horizon(config: CapeConfig, space: str) -> int:
    """The longest plan (H) a model of `config` can score in `space`."""
    check_name("space", space, COST_SPACES)
    return COST_SPACES[space].max_horizon(config)


def space_width(model: CapeModel, space: str) -> tuple[int, str]:
    """Width of a goal token in `space`, and its name for error messages."""
    return COST_SPACES[space].width(model.config)


def candidate_costs(model: CapeModel, ctx: Context, goal: torch.Tensor, cand: torch.Tensor,
                    cfg: CostChoice) -> torch.Tensor:
    """cand: (B, N, H, A) normalised -> costs (B, N), one batched forward pass."""
    mode, metric = COST_MODES[cfg.cost], COST_SPACES[cfg.space]
    if metric.predict is not None:
        u = metric.predict(model, ctx, cand).float()  # (B, N, H, D)
    else:  # (B, N, S, d): S = 1 for a mode that reads the final step alone, else every step
        z = model.predict_final(ctx, cand)[:, :, None] if mode.final_only else model.predict(ctx, cand)
        u = state_tokens(model, z, cfg.space).float()
    return mode.reduce(space_distance(model, u, goal.float()[:, None, None], cfg.space))
