"""Typed results: the wire answers with their arrays as numpy, plus the client-side round-trip time.

`latency_ms` is measured by the client (request sent -> answer parsed, retries included), so
`latency_ms - timing_ms["total"]` is what the network and HTTP cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cape_client.wire import PlanResponse, PredictResponse, RetrieveResponse


@dataclass(frozen=True)
class PlanResult:
    """`actions`: (steps, A) raw units, execute these; `plan`: (H, A) the whole planned sequence."""

    actions: np.ndarray
    plan: np.ndarray
    cost: float
    costs: np.ndarray  # (iterations,) best candidate cost of each CEM iteration
    timing_ms: dict[str, float]
    seed: int | None = None
    horizon: int | None = None
    batch_size: int | None = None
    latency_ms: float = 0.0

    @classmethod
    def from_wire(cls, r: PlanResponse, latency_ms: float) -> PlanResult:
        plan = np.asarray(r.plan, dtype=np.float32)
        return cls(actions=_matrix(r.actions, plan.shape[-1]), plan=plan,
                   cost=r.cost, costs=np.asarray(r.costs, dtype=np.float64), timing_ms=dict(r.timing_ms),
                   seed=r.seed, horizon=r.horizon, batch_size=r.batch_size, latency_ms=latency_ms)


@dataclass(frozen=True)
class PredictResult:
    """`predictions`: (N, H, D) projected predictions (unit vectors); `costs`: (N,) to the goal, if one was sent."""

    predictions: np.ndarray
    costs: np.ndarray | None = None
    latency_ms: float = 0.0

    @classmethod
    def from_wire(cls, r: PredictResponse, latency_ms: float) -> PredictResult:
        costs = None if r.costs is None else np.asarray(r.costs, dtype=np.float64)
        return cls(np.asarray(r.predictions, dtype=np.float32), costs, latency_ms)


@dataclass(frozen=True)
class RetrievalResult:
    """Ranked candidates, best first: `indices` into the request's candidates and their cosine `scores`."""

    indices: np.ndarray
    scores: np.ndarray
    latency_ms: float = 0.0

    @classmethod
    def from_wire(cls, r: RetrieveResponse, latency_ms: float) -> RetrievalResult:
        return cls(np.asarray([x.index for x in r.results], dtype=np.int64),
                   np.asarray([x.score for x in r.results], dtype=np.float64), latency_ms)

    def __len__(self) -> int:
        return len(self.indices)


def _matrix(rows: list[list[float]], width: int) -> np.ndarray:
    """Nested lists -> float32 (n, A); an empty list keeps its width so `.shape[1]` is still A."""
    out = np.asarray(rows, dtype=np.float32)
    return out if out.size else np.zeros((0, width), dtype=np.float32)
