"""Prometheus metrics, in a registry per app (several apps in one process, as in tests, stay separate)."""

from __future__ import annotations

import threading
from collections import deque

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
_BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 32, 64, 128, 256)


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.latency = Histogram("cape_request_duration_seconds", "HTTP request latency per endpoint",
                                 ["endpoint", "method", "model"], buckets=_LATENCY_BUCKETS, registry=r)
        self.requests = Counter("cape_requests", "HTTP requests answered", ["endpoint", "method", "status", "model"],
                                registry=r)
        self.batch_size = Histogram("cape_batch_size", "requests run together in one worker batch", ["kind", "model"],
                                    buckets=_BATCH_BUCKETS, registry=r)
        self.batches = Counter("cape_batches", "worker batches run", ["kind", "model"], registry=r)
        self.queue_depth = Gauge("cape_queue_depth", "requests waiting for the worker", registry=r)
        self.plans = Counter("cape_plans", "plans answered", ["model"], registry=r)
        self.cem_iterations = Counter("cape_cem_iterations", "CEM iterations run, summed over plans", ["model"],
                                      registry=r)
        # One per batched model call: fewer than plans x (iterations + 1) when requests run in lockstep.
        self.plan_forwards = Counter("cape_plan_forward_passes", "batched CEM forward passes", ["model"],
                                     registry=r)
        self.rejected = Counter("cape_queue_rejected", "requests refused because the queue was full", registry=r)
        self.overloaded = Counter("cape_overloaded", "requests refused because the estimated wait exceeded "
                                  "their deadline, or their client's share", registry=r)
        self.memory_trims = Counter("cape_memory_trims", "free heap handed back to the OS after a batch left the "
                                    "process above trim_above x its ready size", registry=r)
        self.abandoned = Counter("cape_abandoned", "jobs not run because their client hung up (before they were "
                                 "queued, or while they waited)", registry=r)
        self.timeouts = Counter("cape_request_timeouts", "requests past their deadline", registry=r)
        self.goal_cache = Counter("cape_goal_cache", "goal-encoding cache lookups", ["result", "model"],
                                  registry=r)
        self.ready = Gauge("cape_ready", "1 once every model is loaded and warmed up", registry=r)
        self.websockets = Gauge("cape_websockets", "open openpi websockets (WS /v1/openpi)", registry=r)

    def add_model(self, name: str) -> None:
        """The per-model plan counters at 0, so a served model's series exist before its first plan."""
        for counter in (self.plans, self.cem_iterations, self.plan_forwards):
            counter.labels(model=name)


def record_request(metrics: Metrics, endpoint: str, method: str, status: int, model: str, seconds: float) -> None:
    """One answered request (an HTTP request, or an openpi message with method "WS")."""
    metrics.latency.labels(endpoint=endpoint, method=method, model=model).observe(seconds)
    metrics.requests.labels(endpoint=endpoint, method=method, status=str(status), model=model).inc()


class RecentTimes:
    """The last `size` durations in ms of one kind of job (/v1/info's `recent_plan_ms`): what a client can
    expect now, under today's load, which the all-time Prometheus histogram does not say."""

    def __init__(self, size: int = 100) -> None:
        self._ms: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()  # added to by the worker thread, read by request handlers

    def add(self, ms: float) -> None:
        with self._lock:
            self._ms.append(float(ms))

    def summary(self) -> dict[str, float]:
        """{count, p50, p95, last} in ms; empty before the first job."""
        with self._lock:
            ms = np.asarray(self._ms, dtype=np.float64)
        if not ms.size:
            return {}
        return {"count": float(ms.size), "p50": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                "last": float(ms[-1])}
