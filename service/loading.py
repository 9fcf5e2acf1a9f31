"""Loading a served model into an engine, in the worker thread: its dtype, its compiled predictor (CAPE_COMPILE),
its warm-up, and the timing of the short plans that tell admission what each of its cost spaces costs before
the first request."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Hashable, Iterator

import numpy as np
import torch
from cape_client.images import image_b64
from cape_client.wire import PlanRequest

from cape.compiled import compile_predictor
from cape.model import CapeModel
from cape.plan.costs import model_spaces, space_horizon
from service.engine import Engine, warmup_jobs
from service.jobs import PlanJob
from service.metrics import Metrics
from service.settings import Settings

log = logging.getLogger("cape.service")
Loader = Callable[[Settings], CapeModel]


def load_engine(name: str, settings: Settings, loader: Loader, bf16: bool) -> Engine:
    """Model `name` loaded (`loader`), cast, and warmed up: first-call allocations happen before it is ready.
    Its engine counts into a metrics registry of its own until the worker hands it the served one."""
    model = loader(settings.for_model(name))
    if bf16:
        model.cast(torch.bfloat16)  # bf16 weights: faster than autocast, which re-casts on every call
    engine = Engine(model, name=name, goal_cache_size=settings.goal_cache_size, metrics=Metrics())
    with torch.inference_mode():
        for job in warmup_jobs(model, settings.space_for(model.config)):
            engine.run([job])
        if settings.compile:
            compile_default_plan(engine, settings)
    log.info("model ready", extra={"model": name, "checkpoint": str(settings.for_model(name).checkpoint)})
    return engine


def compile_default_plan(engine: Engine, settings: Settings) -> None:
    """Compile the predictor for one request's default CEM plan (the shapes every final-step cost shares, the
    latent space's horizon; cape/compiled.py) now, so no request waits for inductor. Other shapes (batches of
    several requests, other samples or horizons) stay eager."""
    cfg, s = engine.model.config, settings
    horizon = min(s.default_horizon, cfg.horizon, space_horizon(cfg, "latent"))
    samples = min(s.default_samples, s.max_samples)  # as time_default_plans: what a request naming none gets
    step = compile_predictor(engine.model)
    try:
        step.allow(batch=1, samples=samples, horizon=horizon)
        step.warm()
    except Exception as exc:  # inductor needs a C++ compiler and can fail inside: serve eagerly, not at all
        step.remove()
        log.warning(f"compiling the predictor failed ({type(exc).__name__}: {exc}); planning eagerly (inductor "
                    "needs a C++ compiler, e.g. g++: install one, or unset CAPE_COMPILE)", exc_info=True,
                    extra={"model": engine.name})
        return
    log.info("predictor compiled", extra={"model": engine.name, "compile_s": step.seconds})


def time_default_plans(engine: Engine, settings: Settings) -> Iterator[tuple[Hashable, float, float]]:
    """(cost class, units, ms) of a short plan (two iterations) at the default samples and horizon in each cost
    space of the engine's model: a space's step costs anything from a small MLP's to a frame decoder's, and
    full default plans would take several times the start-up. The defaults are kept within the limits (a
    bench may set them lower); the goal cache is emptied after."""
    s, cfg = settings, engine.model.config
    frame = image_b64(np.zeros((8, 8, 3), dtype=np.uint8))
    with torch.inference_mode():
        for space in model_spaces(engine.model):
            request = PlanRequest(image=frame, goal=frame, seed=0, space=space,
                                  horizon=min(s.default_horizon, cfg.horizon, space_horizon(cfg, space)),
                                  samples=min(s.default_samples, s.max_samples),
                                  iterations=min(2, s.max_iterations))
            job = PlanJob.build(request, cfg, s)
            t0 = time.perf_counter()
            engine.run([job])
            yield job.cost_class, job.units, 1000 * (time.perf_counter() - t0)
    engine.clear_cache()
