"""One thread owns the models and the device and runs every torch call; routes only enqueue and await.

Several models (CAPE_CHECKPOINTS) share this one thread and its queue: a job carries its model's name, and only
jobs of the same model are batched (the batch key includes it). One thread, not one per model: admission comes
before the body that names the model, the adaptive thread count (cape.threads) is one controller per process,
and the models share the CPU cores anyway, so the bounded queue and the wait estimate stay true of what they
share (measured, with its caveats: docs/service.md, "Several models").

The queue is bounded (full -> `QueueFullError`, answered 503 with Retry-After). The batcher takes the oldest
job of the least-served client (service.admission.Shares), then gathers queued jobs with the same key (same
kind and, for /plan, the same CEM config), at most `max_batch` and one client's share of estimated work in
all, and runs them as one batch; jobs of other keys keep their place. It waits for more only while requests
are still *arriving* (bodies in, not yet queued: `arrive`/`submit(arrived=True)`), and never longer than
`max_wait_ms`: a lone request runs at once, and a burst runs as soon as all of it is queued.
Every job carries a deadline: one that expired while queued is dropped without running, and one whose client
hung up is withdrawn (`withdraw`) from the queue.

Admission (`admit`) happens before a request's body is read, and reserves nothing (an upload in progress,
however slow, takes no place): it is refused when the queue and the requests on their way to it (bodies in)
already hold `queue_size`, or when the estimated wait — the work ahead and a typical job of the request's
kind — exceeds what is left of its deadline. Queueing (`submit`) checks again with the job's own cost, known
from its knobs (service.admission.Costs): over its client's share (`ShareExceededError`, 429), or past its
deadline (`OverloadedError`, 503), it is refused at once.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import torch
from pydantic import BaseModel

from cape import threads
from cape.allocator import bound_kernel_caches, keep_freed_memory, release_free_memory, resident_bytes
from cape.model import CapeModel
from service.admission import (
    BusyError,
    Costs,
    OverloadedError,
    QueueFullError,
    ShareExceededError,
    Shares,
)
from service.engine import Engine
from service.jobs import Job, PlanJob
from service.loading import Loader, load_engine, time_default_plans
from service.metrics import Metrics, RecentTimes
from service.settings import Settings
from service.validation import json_values_limit

log = logging.getLogger("cape.service")
ANONYMOUS = "anonymous"  # the client of a job submitted without one (warm-up, tests)
__all__ = ["BusyError", "Loader", "NotReadyError", "OverloadedError", "QueueFullError", "ShareExceededError",
           "UnknownModelError", "Worker"]


class NotReadyError(Exception):
    """The model is not loaded and warmed up (yet, or its load failed)."""


class UnknownModelError(LookupError):
    """A request named a model this server does not serve; the message names the ones it does."""

    def __init__(self, name: str, known: list[str]) -> None:
        super().__init__(f"no model named {name!r} on this server (it serves {', '.join(map(repr, known))}; "
                         "fix: send one of them as `model`, or leave it out for the first; GET /v1/models)")


@dataclass(eq=False)
class _Work:
    kind: str
    model: str
    job: Job[Any, Any]
    deadline: float  # time.monotonic()
    client: str = ANONYMOUS
    est_ms: float = 0.0  # the job's estimated cost when it was queued (service.admission)
    enqueued: float = field(default_factory=time.monotonic)
    future: cf.Future = field(default_factory=cf.Future)


class Worker:
    def __init__(self, settings: Settings, loader: Loader, metrics: Metrics) -> None:
        self.settings, self.loader, self.metrics = settings, loader, metrics
        self.names = list(settings.model_paths)  # the default first
        self.engines: dict[str, Engine] = {}  # filled by the worker thread; complete once `ready` is set
        self.ready = threading.Event()
        self.max_json_values: int | None = None  # the most values a legal body holds, once the models are known
        self.load_error: str | None = None
        self._queue: deque[_Work] = deque()
        # Requests whose bodies arrived, not yet queued, by kind: the batcher may wait for them, and admission
        # counts their cost.
        self._arriving_kinds: Counter[str] = Counter()
        self._cond = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._main, name="cape-worker", daemon=True)
        self.recent_plan_ms = {name: RecentTimes() for name in self.names}
        # The recent batches' cost rates, each client's queued work (lock held: the worker thread writes,
        # admission reads), and the batch running now (monotonic start, expected ms): what admission's wait
        # estimate and the batcher's fair order are made of.
        self.costs, self.shares = Costs(), Shares()
        self._running: tuple[float, float] | None = None
        self._ready_rss: int | None = None  # resident bytes once loaded and warmed up (cape.allocator)

    @property
    def engine(self) -> Engine | None:
        """The default model's engine (None until every model is loaded)."""
        return self.engines.get(self.names[0]) if self.ready.is_set() else None

    @property
    def model(self) -> CapeModel:
        return self.engine_for(None)[1].model

    def engine_for(self, name: str | None) -> tuple[str, Engine]:
        """The served name and engine of model `name` (None: the default); UnknownModelError, NotReadyError."""
        name = self.names[0] if name is None else name
        if name not in self.names:
            raise UnknownModelError(name, self.names)
        if not self.ready.is_set():
            raise NotReadyError(self.load_error or "the model is still loading")
        return name, self.engines[name]

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(timeout)
        with self._cond:  # whatever is still queued will never run: answer it now instead of at its deadline
            while self._queue:
                work = self._queue.popleft()
                if work.future.set_running_or_notify_cancel():
                    work.future.set_exception(NotReadyError("the server is shutting down"))

    def admit(self, kind: str, budget_s: float) -> None:
        """Check a request of `kind` before its body is read, or refuse it (QueueFullError, OverloadedError).

        Admission reserves nothing: a request counts only once its body has arrived (`arrive`), so clients that
        upload slowly hold their own connections and time limits, never places in the queue. `budget_s`: what
        is left of its deadline.
        """
        with self._cond:
            ahead_ms = self._backlog_ms()
            if len(self._queue) + self._arriving >= self.settings.queue_size:
                self.metrics.rejected.inc()
                raise QueueFullError(f"the queue is full ({self.settings.queue_size} requests waiting or on "
                                     "their way)", ahead_ms / 1000)
            if (wait_ms := ahead_ms + self.costs.typical_ms(kind)) > 1000 * budget_s:
                self.metrics.overloaded.inc()
                raise OverloadedError(f"the estimated wait ({wait_ms / 1000:.1f} s) exceeds the request's "
                                      f"deadline ({budget_s:.1f} s left)", ahead_ms / 1000)

    def arrive(self, kind: str) -> None:
        """An admitted request's body has arrived: it counts as on its way to the queue (the batcher may wait
        for it) until `submit(arrived=True)` or `depart`."""
        with self._cond:
            self._count_arrival(kind, +1)

    def depart(self, kind: str) -> None:
        """An arrived request finished without submitting (an error answer): stop waiting for it."""
        with self._cond:
            self._count_arrival(kind, -1)

    def submit(self, job: Job[Any, Any], timeout_s: float, *, arrived: bool = False,
               model: str | None = None, client: str = ANONYMOUS) -> cf.Future:
        """Enqueue `job` for `model` (None: the default) from `client`; the future resolves to its answer (its
        kind's `response` model) or raises its exception.

        Refused (BusyError) when the queue is full, when the work ahead and the job's own estimated cost would
        pass its deadline, or when the client's queued work and the job's would pass its share.
        `arrived`: the request was counted by `arrive`; it stops counting here, atomically with queueing.
        """
        work = _Work(job.kind, model or self.names[0], job, time.monotonic() + timeout_s, client)
        with self._cond:
            if arrived:
                self._count_arrival(job.kind, -1)
            if not self.ready.is_set():
                raise NotReadyError(self.load_error or "the model is still loading")
            if len(self._queue) >= self.settings.queue_size:
                self.metrics.rejected.inc()
                raise QueueFullError(f"the queue is full ({self.settings.queue_size} requests waiting)",
                                     self._backlog_ms() / 1000)
            work.est_ms = self.costs.job_ms(work.model, job.cost_class, job.units)
            self._check_cost(work, timeout_s)
            self.shares.add(client, work.est_ms)
            self._queue.append(work)
            self.metrics.queue_depth.set(len(self._queue))
            self._cond.notify()
        return work.future

    def _check_cost(self, work: _Work, timeout_s: float) -> None:
        """(lock held) Refuse a job that would take its client over its share, or that cannot finish in time."""
        ahead_ms, share_ms = self._backlog_ms(), 1000 * self.settings.client_share_s
        held = self.shares.pending.get(work.client, 0.0)
        if held > 0 and held + work.est_ms > share_ms:
            self.metrics.overloaded.inc()
            raise ShareExceededError(f"this client's queued and running work ({held / 1000:.1f} s estimated) and "
                                     f"this request's ({work.est_ms / 1000:.1f} s) exceed its share "
                                     f"client_share_s={self.settings.client_share_s}; fix: wait for its answers "
                                     "before sending more", held / 1000)
        if work.est_ms > 0 and ahead_ms + work.est_ms > 1000 * timeout_s:
            self.metrics.overloaded.inc()
            raise OverloadedError(f"the estimated wait ({ahead_ms / 1000:.1f} s) and this request's own work "
                                  f"({work.est_ms / 1000:.1f} s) exceed its deadline ({timeout_s:.1f} s left); "
                                  "fix: fewer samples or iterations, or retry later", ahead_ms / 1000)

    def withdraw(self, future: cf.Future) -> bool:
        """Its client hung up: cancel the job unless it has started, and free its place in the queue."""
        if not future.cancel():
            return False
        with self._cond:
            for work in self._queue:
                if work.future is future:
                    self._queue.remove(work)
                    self.shares.done(work.client, work.est_ms)
                    break
            self.metrics.queue_depth.set(len(self._queue))
        return True

    @property
    def _arriving(self) -> int:
        """(lock held) Admitted requests of every kind on their way to the queue."""
        return self._arriving_kinds.total()

    def _count_arrival(self, kind: str, delta: int) -> None:
        """(lock held) One more (+1) or one fewer (-1) admitted request on its way to the queue."""
        self._arriving_kinds[kind] += delta
        if delta < 0:
            self._cond.notify_all()  # the batcher may be waiting for it

    def _backlog_ms(self) -> float:
        """Estimated ms until the worker is through with what is queued, arriving and running (lock held)."""
        queued = sum(w.est_ms for w in self._queue)
        arriving = sum(self.costs.typical_ms(k) * n for k, n in self._arriving_kinds.items())
        running = 0.0
        if (now := self._running) is not None:
            running = max(now[1] - 1000 * (time.monotonic() - now[0]), 0.0)
        return queued + arriving + running

    # --- the worker thread -------------------------------------------------------------------------------

    def _main(self) -> None:
        if not self._load():
            return
        with torch.inference_mode():
            while (batch := self._next_batch()) is not None:
                try:
                    self._run(batch)
                except Exception as exc:  # a bug here must not kill the only thread that runs the model
                    log.exception("worker batch failed")
                    for w in batch:
                        if not w.future.done():
                            w.future.set_exception(exc)

    def _load(self) -> bool:
        """Load every model and warm it up, in this thread (it owns them from here on); ready once all are."""
        name = self.names[0]
        try:
            keep_freed_memory()  # also when the app is served without the `cape` command
            bound_kernel_caches(self.settings.kernel_cache)  # before the first matmul: RSS bounded across shapes
            threads.install(self.settings.threads)  # from this thread: it runs every forward
            choice = self.settings.dtype_choice  # CAPE_DTYPE, auto resolved (cape/dtype.py)
            log.info(f"dtype {choice.dtype}: {choice.reason}",
                     extra={"dtype": choice.dtype, "dtype_reason": choice.reason})
            for name in self.names:
                self.engines[name] = load_engine(name, self.settings, self.loader, choice.dtype == "bf16")
                timings = list(time_default_plans(self.engines[name], self.settings))  # torch: not under the lock
                with self._cond:
                    for cost_class, units, ms in timings:
                        self.costs.record(name, cost_class, units, ms, 1)
                self.metrics.add_model(name)
                self.engines[name].metrics = self.metrics  # warm-up does not count in the served metrics
            self.max_json_values = json_values_limit(self.settings, [e.model.config for e in self.engines.values()])
        except Exception as exc:
            log.exception("loading the model failed", extra={"model": name})
            which = f" {name!r}" if len(self.names) > 1 else ""
            self.load_error = f"loading the model{which} failed: {exc}"
            return False
        self._ready_rss = resident_bytes()
        self.ready.set()
        self.metrics.ready.set(1)
        return True

    def _next_batch(self) -> list[_Work] | None:
        with self._cond:
            while not self._queue and not self._stopping:
                self._cond.wait()
            if self._stopping:
                return None
            batch = [self._fair_head()]
            until = time.monotonic() + self.settings.max_wait_ms / 1000
            while len(batch) < self.settings.max_batch:
                self._take_matching(batch)
                remaining = until - time.monotonic()
                if len(batch) >= self.settings.max_batch or remaining <= 0 or self._stopping \
                        or self._arriving <= 0:
                    break
                self._cond.wait(remaining)
            self.metrics.queue_depth.set(len(self._queue))
            return batch

    def _fair_head(self) -> _Work:
        """(lock held) The oldest job of the least-served client (service.admission.Shares), out of the queue."""
        head = min(self._queue, key=lambda w: (self.shares.order(w.client), w.enqueued))
        self._queue.remove(head)
        return head

    def _take_matching(self, batch: list[_Work]) -> None:
        """Move queued jobs with the batch's key into it, oldest first (caller holds the lock), while the batch's
        estimated cost stays within one client's share: a batch is not preempted, so that bounds what any
        other request waits behind."""
        model, key = batch[0].model, batch[0].job.key
        budget_ms = max(1000 * self.settings.client_share_s, batch[0].est_ms)
        for work in list(self._queue):
            if len(batch) >= self.settings.max_batch:
                return
            if sum(w.est_ms for w in batch) + work.est_ms > budget_ms:
                continue
            if work.model == model and work.job.key == key:  # models never share a forward
                self._queue.remove(work)
                batch.append(work)

    def _run(self, batch: list[_Work]) -> None:
        started = time.monotonic()
        try:
            self._run_live([w for w in batch if self._claim(w)], started)
        finally:
            self._settle(batch, 1000 * (time.monotonic() - started))
            self._trim_if_grown()

    def _run_live(self, live: list[_Work], started: float) -> None:
        if not live:
            return
        labels = {"kind": live[0].kind, "model": live[0].model}
        self.metrics.batch_size.labels(**labels).observe(len(live))
        self.metrics.batches.labels(**labels).inc()
        self._running = (started, sum(w.est_ms for w in live))
        try:
            results = self._execute(live[0].model, [w.job for w in live])
        except Exception as exc:
            if len(live) == 1:
                live[0].future.set_exception(exc)
                return
            # One bad request must not fail the others: rerun each alone, each gets its own answer.
            for w in live:
                self._run_one(w)
            return
        finally:
            self._running = None
        self._record_cost(live, 1000 * (time.monotonic() - started))
        for w, r in zip(live, results, strict=True):
            self._deliver(w, r, started)

    def _trim_if_grown(self) -> None:
        """After a batch that left the process above `trim_above` x its ready size (a rare big request: the
        usual ones stay below, and keep their freed memory for reuse), hand the free heap back to the OS."""
        rss = resident_bytes()
        if self._ready_rss and rss and rss > self.settings.trim_above * self._ready_rss:
            release_free_memory()
            self.metrics.memory_trims.inc()

    def _record_cost(self, live: list[_Work], ms: float) -> None:
        with self._cond:
            self.costs.record(live[0].model, live[0].job.cost_class, sum(w.job.units for w in live), ms, len(live))

    def _settle(self, batch: list[_Work], ms: float) -> None:
        """The batch left the worker: its clients' queued work shrinks, and each is charged its part of `ms`."""
        units = sum(w.job.units for w in batch) or 1.0
        with self._cond:
            for w in batch:
                self.shares.done(w.client, w.est_ms)
                self.shares.serve(w.client, ms * w.job.units / units)
            self.shares.forget_idle(w.client for w in self._queue)

    def _run_one(self, work: _Work) -> None:
        started = time.monotonic()
        try:
            self._deliver(work, self._execute(work.model, [work.job])[0], started)
        except Exception as exc:
            work.future.set_exception(exc)

    def _deliver(self, work: _Work, result: BaseModel, started: float) -> None:
        timing: dict[str, float] | None = getattr(result, "timing_ms", None)
        if timing is not None:
            timing["queue"] = 1000 * (started - work.enqueued)
            if work.kind == PlanJob.kind:  # queue wait + encode + CEM: what a plan costs a caller now
                self.recent_plan_ms[work.model].add(sum(timing[k] for k in ("queue", "encode", "plan")))
        work.future.set_result(result)

    def _execute(self, model: str, jobs: list[Job[Any, Any]]) -> list[BaseModel]:
        return self.engines[model].run(jobs)  # the loop runs only after every model loaded

    def _claim(self, work: _Work) -> bool:
        """Mark `work` running; False when its caller gave up (cancelled) or its deadline passed in the queue."""
        if not work.future.set_running_or_notify_cancel():
            return False
        if time.monotonic() > work.deadline:  # the route counts the timeout when this reaches it
            work.future.set_exception(TimeoutError("the request's deadline passed while it was queued"))
            return False
        return True
