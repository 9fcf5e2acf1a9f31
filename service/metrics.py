"""Prometheus metrics, in a registry per app (several apps in one process, as in tests, stay separate)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
_BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 32, 64, 128, 256)


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.latency = Histogram("cape_request_duration_seconds", "HTTP request latency per endpoint",
                                 ["endpoint", "method"], buckets=_LATENCY_BUCKETS, registry=r)
        self.requests = Counter("cape_requests", "HTTP requests answered", ["endpoint", "method", "status"],
                                registry=r)
        self.batch_size = Histogram("cape_batch_size", "requests run together in one worker batch", ["kind"],
                                    buckets=_BATCH_BUCKETS, registry=r)
        self.batches = Counter("cape_batches", "worker batches run", ["kind"], registry=r)
        self.queue_depth = Gauge("cape_queue_depth", "requests waiting for the worker", registry=r)
        self.plans = Counter("cape_plans", "plans answered", registry=r)
        self.cem_iterations = Counter("cape_cem_iterations", "CEM iterations run, summed over plans", registry=r)
        # One per batched model call: fewer than plans x (iterations + 1) when requests run in lockstep.
        self.plan_forwards = Counter("cape_plan_forward_passes", "batched CEM forward passes", registry=r)
        self.rejected = Counter("cape_queue_rejected", "requests refused because the queue was full", registry=r)
        self.timeouts = Counter("cape_request_timeouts", "requests past their deadline", registry=r)
        self.goal_cache = Counter("cape_goal_cache", "goal-encoding cache lookups", ["result"], registry=r)
        self.ready = Gauge("cape_ready", "1 once the model is loaded and warmed up", registry=r)
