"""Validated work items the routes hand to the worker, one type per kind of work. Jobs with equal `key` can run
as one batch.

A job type is everything the server needs to know about an endpoint's work besides its route and its torch
code: `Job[Request, Response]` names the wire models, its `kind` is the worker's queue and metrics label (a
batch of kind K runs in `Engine.K_batch`, one `Response` per job; a route whose response_model is `Response`
queues this kind: service.bridge), and `build` turns the request into the job, checking every server limit and
model shape before any work is queued.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, Self, TypeVar, get_args, get_origin

import numpy as np
from cape_client import wire
from pydantic import BaseModel

from cape.config import CapeConfig
from cape.plan.cem import DEFAULTS, CEMConfig, default_elites
from cape.plan.costs import space_horizon
from cape.plan.inverse import model_default_planner, model_planners
from service.errors import ApiError
from service.images import Frame
from service.settings import Settings
from service.validation import (
    BoundsTuple,
    Decoder,
    array,
    bounds_of,
    check_horizon,
    check_limit,
    prefix_of,
    seed_of,
)

R = TypeVar("R", bound=BaseModel)
A = TypeVar("A", bound=BaseModel)


class Job(Generic[R, A]):
    """The protocol of a job type (see the module docstring); subclasses are frozen dataclasses."""

    kind: ClassVar[str]
    response: ClassVar[type[BaseModel]]  # the answer type A of Job[R, A]
    # The request fields whose numbers enter the arithmetic: what a non-finite answer is blamed on.
    numbers: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for base in getattr(cls, "__orig_bases__", ()):
            if get_origin(base) is Job:
                cls.response = get_args(base)[1]

    @classmethod
    def build(cls, req: R, cfg: CapeConfig, settings: Settings) -> Self:
        raise NotImplementedError(f"{cls.__name__}.build: turn its wire request into the job")

    @property
    def key(self) -> Hashable:
        return (self.kind,)

    @property
    def units(self) -> float:
        """The job's size in its cost class's units (service.admission): its cost is about proportional."""
        return 1.0

    @property
    def cost_class(self) -> Hashable:
        """Jobs whose cost per unit is alike (service.admission)."""
        return self.kind


def job_types() -> list[type[Job[Any, Any]]]:
    return Job.__subclasses__()


def job_kind(response: Any) -> str | None:
    """The kind of the job whose answer is `response` (a route's response_model); None: the route queues none."""
    return next((t.kind for t in job_types() if t.response is response), None)


@dataclass(frozen=True, eq=False)
class PlanJob(Job[wire.PlanRequest, wire.PlanResponse]):
    kind: ClassVar[str] = "plan"
    numbers: ClassVar[tuple[str, ...]] = ("bounds", "warm_start")

    image: Frame
    goal: Frame
    cfg: CEMConfig  # steps=None: each job slices its own steps from the shared plan
    seed: int
    steps: int
    warm_start: np.ndarray | None  # (H, A) raw units
    bounds: BoundsTuple | None
    prefix: np.ndarray | None = None  # (P, A) raw units, executed before the plan's first action
    planner: str = "cem"  # "inverse": the inverse head's proposal (cape.plan.inverse), cfg's CEM knobs unused

    @property
    def key(self) -> Hashable:
        # plan() runs B problems in lockstep only with one config, one set of bounds and one prefix length.
        return (self.kind, self.planner, self.cfg, self.bounds, 0 if self.prefix is None else len(self.prefix))

    @property
    def units(self) -> float:
        predicted = self.cfg.horizon + (0 if self.prefix is None else len(self.prefix))
        if self.planner == "inverse":
            return float(predicted)  # one head pass and one 1-candidate forward
        return self.cfg.samples * (self.cfg.iterations + 1) * predicted  # candidate steps predicted

    @property
    def cost_class(self) -> Hashable:
        # a step costs far more in some spaces (pixels) than in others, and a proposal almost nothing
        return (self.kind, self.planner, self.cfg.space)

    @classmethod
    def build(cls, req: wire.PlanRequest, cfg: CapeConfig, settings: Settings) -> PlanJob:
        space, planner = req.space or settings.space_for(cfg), req.planner or model_default_planner(cfg)
        if planner not in model_planners(cfg):
            raise ApiError(422, "invalid_request", f"planner={planner!r}: this model has no inverse dynamics head "
                           "(fix: plan with 'cem', or fit one with `cape fit-inverse`)", "planner")
        H, limit = req.horizon or min(settings.default_horizon, cfg.horizon), space_horizon(cfg, space)
        if planner == "inverse":
            limit = cfg.horizon  # the head proposes up to the decoder's horizon, whatever the space
            if req.prefix is not None:
                raise ApiError(422, "invalid_request", "planner='inverse' proposes from the image only and takes no "
                               "prefix (fix: send the frame after the prefix, or plan with 'cem')", "prefix")
        if limit < H:
            raise ApiError(422, "limit_exceeded", f"horizon={H} exceeds the model's max horizon {limit} in "
                           f"space={space!r}", "horizon")
        samples = req.samples or settings.default_samples
        iterations = req.iterations or settings.default_iterations
        check_limit("samples", samples, "max_samples", settings.max_samples)
        check_limit("iterations", iterations, "max_iterations", settings.max_iterations)
        elites = req.elites or default_elites(samples, settings.default_elites)
        # CEMConfig checks elites <= samples and steps <= horizon itself (CapeInputError with the field -> 422).
        cem = CEMConfig(horizon=H, samples=samples, elites=elites, iterations=iterations, steps=req.steps,
                        cost=req.cost or DEFAULTS.cost, space=space)
        warm = None if req.warm_start is None else array(req.warm_start, "warm_start", (H, cfg.action_dim))
        bounds = bounds_of(req.bounds, cfg.action_dim)
        prefix = prefix_of(req.prefix, cfg, limit - H, bounds)
        decode = Decoder(settings, cfg)
        return cls(image=decode(req.image, "image"), goal=decode(req.goal, "goal"),
                   cfg=dataclasses.replace(cem, steps=None), seed=seed_of(req.seed),
                   steps=req.steps or H, warm_start=warm, bounds=bounds, prefix=prefix, planner=planner)


@dataclass(frozen=True, eq=False)
class EncodeJob(Job[wire.EncodeRequest, wire.EncodeResponse]):
    kind: ClassVar[str] = "encode"

    frames: list[Frame]

    @property
    def units(self) -> float:
        return float(len(self.frames))

    @classmethod
    def build(cls, req: wire.EncodeRequest, cfg: CapeConfig, settings: Settings) -> EncodeJob:
        check_limit("images", len(req.images), "max_images", settings.max_images)
        decode = Decoder(settings, cfg)
        return cls([decode(img, f"images.{i}") for i, img in enumerate(req.images)])


@dataclass(frozen=True, eq=False)
class PredictJob(Job[wire.PredictRequest, wire.PredictResponse]):
    kind: ClassVar[str] = "predict"
    numbers: ClassVar[tuple[str, ...]] = ("actions",)

    image: Frame
    actions: np.ndarray  # (N, H, A) raw units
    goal: Frame | None

    @property
    def key(self) -> Hashable:
        return (self.kind, self.actions.shape[1])  # candidate counts may differ: they are padded

    @property
    def units(self) -> float:
        return float(self.actions.shape[0] * self.actions.shape[1])

    @classmethod
    def build(cls, req: wire.PredictRequest, cfg: CapeConfig, settings: Settings) -> PredictJob:
        acts = array(req.actions, "actions", (None, None, cfg.action_dim))
        check_limit("actions", acts.shape[0], "max_samples", settings.max_samples)
        check_horizon(acts.shape[1], cfg)
        decode = Decoder(settings, cfg)
        image = decode(req.image, "image")
        return cls(image, acts, None if req.goal is None else decode(req.goal, "goal"))


@dataclass(frozen=True, eq=False)
class RetrieveJob(Job[wire.RetrieveRequest, wire.RetrieveResponse]):
    kind: ClassVar[str] = "retrieve"
    numbers: ClassVar[tuple[str, ...]] = ("actions",)

    image: Frame
    actions: np.ndarray  # (H, A) raw units
    candidates: list[Frame]
    k: int

    @property
    def key(self) -> Hashable:
        return (self.kind, self.actions.shape[0])

    @property
    def units(self) -> float:
        return float(self.actions.shape[0] + len(self.candidates))

    @classmethod
    def build(cls, req: wire.RetrieveRequest, cfg: CapeConfig, settings: Settings) -> RetrieveJob:
        acts = array(req.actions, "actions", (None, cfg.action_dim))
        check_horizon(acts.shape[0], cfg)
        check_limit("candidates", len(req.candidates), "max_candidates", settings.max_candidates)
        if req.k > len(req.candidates):
            raise ApiError(422, "invalid_request", f"k={req.k} is more than the {len(req.candidates)} candidates",
                           "k")
        decode = Decoder(settings, cfg)
        image = decode(req.image, "image")
        return cls(image, acts, [decode(c, f"candidates.{i}") for i, c in enumerate(req.candidates)], req.k)
