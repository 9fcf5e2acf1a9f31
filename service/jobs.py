"""Validated work items the routes hand to the worker. Jobs with equal `key` can run as one batch."""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

import numpy as np

from cape.plan.cem import CEMConfig
from service.images import Frame

BoundsTuple = tuple[tuple[float, ...], tuple[float, ...]]


@dataclass(frozen=True, eq=False)
class PlanJob:
    image: Frame
    goal: Frame
    cfg: CEMConfig  # steps=None: each job slices its own steps from the shared plan
    seed: int
    steps: int
    warm_start: np.ndarray | None  # (H, A) raw units
    bounds: BoundsTuple | None

    @property
    def key(self) -> Hashable:
        # plan() runs B problems in lockstep only with one config and one set of bounds.
        return ("plan", self.cfg, self.bounds)


@dataclass(frozen=True, eq=False)
class EncodeJob:
    frames: list[Frame]

    @property
    def key(self) -> Hashable:
        return ("encode",)


@dataclass(frozen=True, eq=False)
class PredictJob:
    image: Frame
    actions: np.ndarray  # (N, H, A) raw units
    goal: Frame | None

    @property
    def key(self) -> Hashable:
        return ("predict", self.actions.shape[1])  # candidate counts may differ: they are padded


@dataclass(frozen=True, eq=False)
class RetrieveJob:
    image: Frame
    actions: np.ndarray  # (H, A) raw units
    candidates: list[Frame]
    k: int

    @property
    def key(self) -> Hashable:
        return ("retrieve", self.actions.shape[0])


Job = PlanJob | EncodeJob | PredictJob | RetrieveJob
