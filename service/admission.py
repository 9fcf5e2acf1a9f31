"""What the worker's admission and batcher know of the work: each job's estimated cost, and each client's share.

- `Costs`: a job's cost in ms, estimated from its size (`Job.units`: candidates x steps for a plan, images for
  an encode) at the rate the recent batches of its class ran at (`Job.cost_class`: kind, and a plan's cost
  space). The rate is total ms over total units of the last batches, so the big ones, whose cost is nearly all
  arithmetic, weigh most; before the first batch of a class nothing is known and nothing is refused on cost.
- `Shares`: which client (its API key, else its address) has how much estimated work queued or running, and
  how much the worker has served each client with work queued. The batcher starts the next batch with the job
  of the least-served client, so one client's heavy plans queue behind its own and not in front of others'.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Hashable, Iterable
from dataclasses import dataclass, field

_RECENT_BATCHES = 20


@dataclass
class _Rate:
    """The last batches of one cost class: (units, ms) per batch, and the ms of one job in each."""

    batches: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=_RECENT_BATCHES))
    job_ms: deque[float] = field(default_factory=lambda: deque(maxlen=_RECENT_BATCHES))

    def ms_per_unit(self) -> float:
        units = sum(u for u, _ in self.batches)
        return sum(ms for _, ms in self.batches) / units if units > 0 else 0.0

    def typical_ms(self) -> float:
        """The median job: what a request whose size is not known yet (its body is still coming) is counted as."""
        ordered = sorted(self.job_ms)
        return ordered[len(ordered) // 2] if ordered else 0.0


class Costs:
    """Estimated ms of jobs, by cost class (see the module docstring). Called with the worker's lock held."""

    def __init__(self) -> None:
        self._rates: dict[tuple[str, Hashable], _Rate] = defaultdict(_Rate)

    def record(self, model: str, cost_class: Hashable, units: float, ms: float, jobs: int) -> None:
        """A batch of `jobs` jobs and `units` units in all took `ms`."""
        rate = self._rates[(model, cost_class)]
        rate.batches.append((units, ms))
        rate.job_ms.append(ms / jobs)

    def job_ms(self, model: str, cost_class: Hashable, units: float) -> float:
        rate = self._rates.get((model, cost_class))
        return rate.ms_per_unit() * units if rate else 0.0

    def typical_ms(self, kind: str) -> float:
        """A job of `kind` whose model and size are not known yet: the slowest class's median job."""
        return max((r.typical_ms() for (_, c), r in self._rates.items() if _kind(c) == kind), default=0.0)


def _kind(cost_class: Hashable) -> Hashable:
    return cost_class[0] if isinstance(cost_class, tuple) else cost_class


class Shares:
    """Per-client estimated work (ms) queued or running, and work served while the client had work queued."""

    def __init__(self) -> None:
        self.pending: dict[str, float] = defaultdict(float)
        self._served: dict[str, float] = defaultdict(float)

    def add(self, client: str, ms: float) -> None:
        self.pending[client] += ms

    def done(self, client: str, ms: float) -> None:
        """`ms` of the client's estimated work left the queue (ran, expired or withdrawn)."""
        self.pending[client] -= ms
        if self.pending[client] <= 1e-9:
            del self.pending[client]

    def serve(self, client: str, ms: float) -> None:
        self._served[client] += ms

    def order(self, client: str) -> float:
        """Sort key of a queued job's client: the least served goes first."""
        return self._served.get(client, 0.0)

    def forget_idle(self, waiting: Iterable[str]) -> None:
        """Clients with nothing queued start afresh: a robot that sends one plan at a time always goes first."""
        keep = set(waiting)
        for client in [c for c in self._served if c not in keep]:
            del self._served[client]
