"""The torch side of the service: batches of jobs -> their wire answers. Only the worker thread calls this module.

A batch of jobs of kind K (service.jobs) runs in `Engine.K_batch`, which returns one `response` model per job.

- /plan: each request's context and goal token are computed on its own image (batch of one), so they are
  bit-identical to an unbatched request; then all requests of the batch run CEM in lockstep in one
  `plan()` call (B problems, each with its own seed, warm start and steps).
- /encode, /predict, /retrieve: images of the same size are concatenated into one forward.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict, defaultdict
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from cape_client.wire import EncodeResponse, PlanResponse, PredictResponse, RetrieveResponse, RetrieveResult
from pydantic import BaseModel, ValidationError

from cape.errors import CapeInputError
from cape.model import CapeModel, Context
from cape.plan.cem import Bounds, CEMConfig, candidate_costs, goal_tokens, plan
from cape.plan.inverse import plan_inverse_images
from service.images import Frame
from service.jobs import EncodeJob, Job, PlanJob, PredictJob, RetrieveJob
from service.metrics import Metrics
from service.settings import DEFAULT_MODEL_NAME

_CHUNK = 64  # images per encoder forward: bounds peak memory on large /retrieve requests


class Engine:
    def __init__(self, model: CapeModel, *, goal_cache_size: int, metrics: Metrics,
                 name: str = DEFAULT_MODEL_NAME) -> None:
        # The model's own dtype decides the precision (CAPE_DTYPE=bf16 casts its weights at load time).
        self.model, self.name, self.metrics = model, name, metrics  # name: the served one, the metrics' label
        self.cache_size = goal_cache_size
        self.parameters = model.dynamics_parameters()  # for /v1/info, so that route touches no torch object
        self._goals: OrderedDict[tuple[str, str], torch.Tensor] = OrderedDict()  # (digest, space) -> (1, p); LRU

    def run(self, jobs: Sequence[Job[Any, Any]]) -> list[BaseModel]:
        """One batch of jobs of one kind -> one answer each, by the kind's method (`plan` -> `plan_batch`).

        An answer with NaN or Inf (the wire models refuse them) is the request's numbers overflowing the
        model's arithmetic: a CapeInputError (422) naming them; in a batch, the worker reruns each job alone.
        """
        try:
            return getattr(self, f"{jobs[0].kind}_batch")(jobs)
        except ValidationError as exc:
            bad = [e for e in exc.errors() if e["type"] == "finite_number"]
            if not bad:
                raise
            raise _non_finite(jobs[0], ".".join(map(str, bad[0]["loc"]))) from exc

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    # --- /plan ------------------------------------------------------------------------------------------

    def plan_batch(self, jobs: list[PlanJob]) -> list[PlanResponse]:
        """The batch's planner (the batcher groups jobs of one planner): CEM, or the inverse head's proposal."""
        return self.inverse_batch(jobs) if jobs[0].planner == "inverse" else self.cem_batch(jobs)

    def inverse_batch(self, jobs: list[PlanJob]) -> list[PlanResponse]:
        """One proposal per request on its own image (batch of one: bit-identical to an unbatched request)."""
        cfg, out = jobs[0].cfg, []
        for j in jobs:
            _, info = plan_inverse_images(self.model, _batch([j.image]), _batch([j.goal]), cfg.horizon,
                                          bounds=_bounds(j))
            timing = {"encode": info.timing_ms["encode"], "plan": info.timing_ms["plan"]}
            out.append(PlanResponse(actions=info.plan[0, : j.steps].tolist(), plan=info.plan[0].tolist(),
                                    cost=float(info.cost[0]), costs=info.costs[0].tolist(), timing_ms=timing,
                                    seed=j.seed, horizon=cfg.horizon, batch_size=len(jobs)))
        self.metrics.plans.labels(model=self.name).inc(len(jobs))
        return out

    def cem_batch(self, jobs: list[PlanJob]) -> list[PlanResponse]:
        t0, cfg = time.perf_counter(), jobs[0].cfg  # the batcher groups jobs of one CEMConfig
        ctxs = [self.model.context(_batch([j.image])) for j in jobs]
        goals = [self.goal_token(j.goal, cfg.space) for j in jobs]
        encode_ms = 1000 * (time.perf_counter() - t0)
        prefix = self._prefix(jobs)
        _, info = plan(self.model, Context.concat(ctxs), torch.cat(goals), cfg, bounds=_bounds(jobs[0]),
                       warm_start=self._warm(jobs), seeds=[j.seed for j in jobs], prefix=prefix)
        predicted = info.mean if prefix is None else torch.cat([prefix, info.mean], 1)  # what the cost scored
        costs = self._final_costs(ctxs, goals, predicted, cfg) if len(jobs) > 1 else info.cost.tolist()
        m = self.metrics
        m.plans.labels(model=self.name).inc(len(jobs))
        m.cem_iterations.labels(model=self.name).inc(len(jobs) * cfg.iterations)
        m.plan_forwards.labels(model=self.name).inc(cfg.iterations + 1)
        timing = {"encode": encode_ms, "plan": info.timing_ms["plan"]}
        return [PlanResponse(
            actions=info.plan[b, : j.steps].tolist(), plan=info.plan[b].tolist(), cost=costs[b],
            costs=info.costs[b].tolist(), timing_ms=dict(timing), seed=j.seed, horizon=cfg.horizon,
            batch_size=len(jobs)) for b, j in enumerate(jobs)]

    def _final_costs(self, ctxs: list[Context], goals: list[torch.Tensor], mean: torch.Tensor,
                     cfg: CEMConfig) -> list[float]:
        """plan()'s cost of mu^J is one (B, 1) forward whose last bits depend on B: recompute it per request on
        its own context, so a batched answer is bit-identical to the unbatched one (one cheap pass each)."""
        full = dataclasses.replace(cfg, horizon=mean.shape[1])  # a prefix's steps too
        return [float(candidate_costs(self.model, c, g, mean[b : b + 1, None], full)[0, 0])
                for b, (c, g) in enumerate(zip(ctxs, goals, strict=True))]

    def _prefix(self, jobs: list[PlanJob]) -> torch.Tensor | None:
        """(B, P, A) normalised prefixes (the batcher groups jobs of one prefix length), or None."""
        if jobs[0].prefix is None:
            return None
        return torch.stack([self._normalised(j.prefix) for j in jobs if j.prefix is not None])

    def _warm(self, jobs: list[PlanJob]) -> torch.Tensor | None:
        """(B, H, A) normalised warm starts; zeros (= the default mu^0) for requests without one."""
        if all(j.warm_start is None for j in jobs):
            return None
        cfg = jobs[0].cfg
        warm = torch.zeros(len(jobs), cfg.horizon, self.model.config.action_dim, device=self.device)
        for b, j in enumerate(jobs):
            if j.warm_start is not None:
                warm[b] = self.model.normalize_actions(torch.as_tensor(j.warm_start, device=self.device))
        return warm

    def goal_token(self, frame: Frame, space: str) -> torch.Tensor:
        """(1, p) goal token in the cost `space`, cached by the image's hash: an MPC loop sends the same goal
        every step."""
        key = (frame.digest, space)
        hit = self._goals.get(key)
        self.metrics.goal_cache.labels(result="hit" if hit is not None else "miss", model=self.name).inc()
        if hit is not None:
            self._goals.move_to_end(key)
            return hit
        token = goal_tokens(self.model, self.model.context(_batch([frame])), space)
        if self.cache_size > 0:
            self._goals[key] = token
            while len(self._goals) > self.cache_size:
                self._goals.popitem(last=False)
        return token

    def clear_cache(self) -> None:
        self._goals.clear()

    # --- /encode, /predict, /retrieve ------------------------------------------------------------------

    def encode_batch(self, jobs: list[EncodeJob]) -> list[EncodeResponse]:
        frames = [f for j in jobs for f in j.frames]
        emb = self.embed(frames).tolist()
        out, start = [], 0
        for j in jobs:
            out.append(EncodeResponse(embeddings=emb[start : start + len(j.frames)]))
            start += len(j.frames)
        return out

    def predict_batch(self, jobs: list[PredictJob]) -> list[PredictResponse]:
        n_max = max(j.actions.shape[0] for j in jobs)
        acts = torch.zeros(len(jobs), n_max, *jobs[0].actions.shape[1:], device=self.device)
        for b, j in enumerate(jobs):  # padding candidates are independent of the real ones (per-candidate attn)
            acts[b, : j.actions.shape[0]] = self._normalised(j.actions)
        u = self.model.project(self.model.predict(self.contexts([j.image for j in jobs]), acts)).float()
        return [self._prediction(u[b, : j.actions.shape[0]], j) for b, j in enumerate(jobs)]

    def _prediction(self, u: torch.Tensor, job: PredictJob) -> PredictResponse:
        """u: (N, H, p) -> predictions, and costs 1 - cos(final prediction, goal) when a goal is given."""
        costs = None
        if job.goal is not None:
            goal = self.goal_token(job.goal, "projected").float()[0]
            costs = (1.0 - (u[:, -1] * goal).sum(-1)).tolist()
        return PredictResponse(predictions=u.tolist(), costs=costs)

    def retrieve_batch(self, jobs: list[RetrieveJob]) -> list[RetrieveResponse]:
        acts = torch.stack([self._normalised(j.actions) for j in jobs])[:, None]  # (B, 1, H, A)
        z = self.model.predict(self.contexts([j.image for j in jobs]), acts)[:, 0, -1]
        queries = self.model.project(z).float()  # (B, p)
        keys = self.embed([f for j in jobs for f in j.candidates])
        out, start = [], 0
        for b, j in enumerate(jobs):
            scores = keys[start : start + len(j.candidates)] @ queries[b]
            start += len(j.candidates)
            top = scores.topk(min(j.k, scores.shape[0]))
            out.append(RetrieveResponse(results=[
                RetrieveResult(index=int(i), score=float(s))
                for s, i in zip(top.values, top.indices, strict=True)]))
        return out

    # --- shared ------------------------------------------------------------------------------------------

    def embed(self, frames: Sequence[Frame]) -> torch.Tensor:
        """Frames -> projected empty-action state tokens (n, p), fp32. In chunks: a Context holds every decoder
        layer's K/V, ~0.5 MB per frame for the demo model, 0.5 GB for 1,024 /retrieve candidates at once."""
        return torch.cat([self.model.project(self.model.encode_state(self.contexts(frames[i : i + _CHUNK]))).float()
                          for i in range(0, len(frames), _CHUNK)])

    def contexts(self, frames: Sequence[Frame]) -> Context:
        """One Context for `frames`, in order; frames of equal size share a forward (chunks of 64)."""
        groups: dict[tuple[int, ...], list[int]] = defaultdict(list)
        for i, f in enumerate(frames):
            groups[f.array.shape].append(i)
        parts, order = [], []
        for idx in groups.values():
            for chunk in _chunks(idx, _CHUNK):
                parts.append(self.model.context(_batch([frames[i] for i in chunk])))
                order += chunk
        ctx = Context.concat(parts)
        return ctx if order == sorted(order) else ctx.select(torch.as_tensor(np.argsort(order)))

    def _normalised(self, raw: np.ndarray) -> torch.Tensor:
        return self.model.normalize_actions(torch.as_tensor(raw, dtype=torch.float32, device=self.device))


def _non_finite(job: Job[Any, Any], where: str) -> CapeInputError:
    fields = job.numbers or ("the request",)
    return CapeInputError(f"the answer's {where} would not be finite: the values in {', '.join(fields)} are too "
                          "large for the model's arithmetic (fix: send values within the action contract's "
                          "low/high, GET /v1/info)", fields[0])


def warmup_jobs(model: CapeModel, space: str) -> tuple[PlanJob, EncodeJob]:
    """A tiny plan and encode on a black frame: first-call allocations happen before /readyz says ready."""
    size = model.config.image_size
    frame = Frame(np.zeros((size, size, 3), dtype=np.uint8), "warmup")
    cfg = CEMConfig(horizon=model.config.horizon, samples=8, elites=2, iterations=1, space=space)
    return PlanJob(frame, frame, cfg, 0, 1, None, None), EncodeJob([frame])


def _bounds(job: PlanJob) -> Bounds | None:
    if job.bounds is None:
        return None
    low, high = job.bounds
    return Bounds(torch.tensor(low, dtype=torch.float32), torch.tensor(high, dtype=torch.float32))


def _batch(frames: Sequence[Frame]) -> torch.Tensor:
    return torch.from_numpy(np.stack([f.array for f in frames]))


def _chunks(items: list[int], size: int) -> Iterator[list[int]]:
    for i in range(0, len(items), size):
        yield items[i : i + size]
