"""What the worker's admission and batcher know of the work: each job's estimated cost, and each client's share.

- `Costs`: a job's cost in ms, estimated from its size (`Job.units`: candidates x steps for a plan, images for
  an encode) at the rate recent jobs of its class and of about its size ran at (`Job.cost_class`: kind, and a
  plan's cost space). The worker times one plan at its default knobs before it is ready, so plans are known
  from the start; for other kinds nothing is refused on cost before their first batch.
- `Shares`: which client (its API key, else its address) has how much estimated work queued or running, and
  how much the worker has served each client with work queued. The batcher starts the next batch with the job
  of the least-served client, so one client's heavy plans queue behind its own and not in front of others'.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Hashable, Iterable
from dataclasses import dataclass, field

_RECENT_BATCHES = 20


class BusyError(Exception):
    """The server cannot take the request now; `retry_after_s` estimates when it could (the work ahead)."""

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class QueueFullError(BusyError):
    """The bounded queue, with the requests on their way to it, holds `queue_size` jobs already."""


class OverloadedError(BusyError):
    """The estimated wait for the work ahead, plus the request's own, is longer than its deadline."""


class ShareExceededError(BusyError):
    """The client's own queued and running work, with this request's, is over its share (`client_share_s`)."""


@dataclass
class _Rate:
    """The last jobs of one cost class, by size (a power-of-two bucket of units): their ms per unit, and the ms
    of each. A job is estimated at its own size's rate, or at the nearest size's when its own is unknown:
    fixed costs weigh differently at each size, so one rate for all would misjudge the small or the big."""

    by_size: dict[int, deque[float]] = field(default_factory=dict)
    job_ms: deque[float] = field(default_factory=lambda: deque(maxlen=_RECENT_BATCHES))

    def add(self, units: float, ms: float) -> None:
        self.by_size.setdefault(_bucket(units), deque(maxlen=_RECENT_BATCHES)).append(ms / max(units, 1e-9))
        self.job_ms.append(ms)

    def estimate(self, units: float) -> float:
        size = _bucket(units)
        nearest = min(self.by_size, key=lambda b: (abs(b - size), -b))
        return _median(self.by_size[nearest]) * units

    def typical_ms(self) -> float:
        """The median job: what a request whose size is not known yet (its body is still coming) is counted as."""
        return _median(self.job_ms)


def _bucket(units: float) -> int:
    return max(units, 1.0).__trunc__().bit_length()


def _median(values: deque[float]) -> float:
    ordered = sorted(values)
    return ordered[len(ordered) // 2] if ordered else 0.0


class Costs:
    """Estimated ms of jobs, by cost class (see the module docstring). Called with the worker's lock held."""

    def __init__(self) -> None:
        self._rates: dict[tuple[str, Hashable], _Rate] = defaultdict(_Rate)

    def record(self, model: str, cost_class: Hashable, units: float, ms: float, jobs: int) -> None:
        """A batch of `jobs` jobs and `units` units in all took `ms`."""
        self._rates[(model, cost_class)].add(units / jobs, ms / jobs)

    def job_ms(self, model: str, cost_class: Hashable, units: float) -> float:
        rate = self._rates.get((model, cost_class))
        return rate.estimate(units) if rate else 0.0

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
