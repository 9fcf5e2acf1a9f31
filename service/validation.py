"""Wire requests -> jobs, checking every server limit and model shape before any work is queued.

Each check raises an `ApiError` that names the field and the limit, so a client mistake is a 4xx here and
never reaches the worker as a 500.
"""

from __future__ import annotations

import dataclasses
import secrets
from typing import Any

import numpy as np
from cape_client.wire import EncodeRequest, PlanRequest, PredictRequest, RetrieveRequest

from cape.bounds import check_bounds
from cape.config import CapeConfig
from cape.images import PixelBudget
from cape.plan.cem import DEFAULTS, CEMConfig, default_elites
from service.errors import ApiError
from service.images import Frame, ImageLimits, decode_b64
from service.jobs import BoundsTuple, EncodeJob, PlanJob, PredictJob, RetrieveJob
from service.settings import Settings


def limits(settings: Settings, cfg: CapeConfig) -> ImageLimits:
    """The per-image limits; frames are resized to the model's image_size as they are decoded."""
    return ImageLimits(settings.max_image_bytes, settings.max_image_pixels, cfg.image_size)


class Decoder:
    """Decodes the images of one request: per-image limits, and max_request_pixels over all of them."""

    def __init__(self, settings: Settings, cfg: CapeConfig) -> None:
        self.limits, self.budget = limits(settings, cfg), PixelBudget(settings.max_request_pixels)

    def __call__(self, text: str, field: str) -> Frame:
        return decode_b64(text, field, self.limits, self.budget)


def check_limit(field: str, value: int, setting: str, limit: int) -> None:
    if value > limit:
        raise ApiError(422, "limit_exceeded", f"{field}={value} exceeds the server limit {setting}={limit}", field)


def plan_job(req: PlanRequest, cfg: CapeConfig, settings: Settings) -> PlanJob:
    H = req.horizon or min(settings.default_horizon, cfg.horizon)
    if cfg.horizon < H:
        raise ApiError(422, "limit_exceeded", f"horizon={H} exceeds the model's max horizon {cfg.horizon}", "horizon")
    samples = req.samples or settings.default_samples
    iterations = req.iterations or settings.default_iterations
    check_limit("samples", samples, "max_samples", settings.max_samples)
    check_limit("iterations", iterations, "max_iterations", settings.max_iterations)
    elites = req.elites or default_elites(samples, settings.default_elites)
    # CEMConfig checks elites <= samples and steps <= horizon itself (CapeInputError with the field -> 422).
    cem = CEMConfig(horizon=H, samples=samples, elites=elites, iterations=iterations, steps=req.steps,
                    cost=req.cost or DEFAULTS.cost, space=req.space or settings.default_space)
    warm = None if req.warm_start is None else array(req.warm_start, "warm_start", (H, cfg.action_dim))
    decode = Decoder(settings, cfg)
    return PlanJob(image=decode(req.image, "image"), goal=decode(req.goal, "goal"),
                   cfg=dataclasses.replace(cem, steps=None), seed=_seed(req.seed),
                   steps=req.steps or H, warm_start=warm, bounds=_bounds(req, cfg.action_dim))


def encode_job(req: EncodeRequest, cfg: CapeConfig, settings: Settings) -> EncodeJob:
    check_limit("images", len(req.images), "max_images", settings.max_images)
    decode = Decoder(settings, cfg)
    return EncodeJob([decode(img, f"images.{i}") for i, img in enumerate(req.images)])


def predict_job(req: PredictRequest, cfg: CapeConfig, settings: Settings) -> PredictJob:
    acts = array(req.actions, "actions", (None, None, cfg.action_dim))
    check_limit("actions", acts.shape[0], "max_samples", settings.max_samples)
    _check_horizon(acts.shape[1], cfg)
    decode = Decoder(settings, cfg)
    image = decode(req.image, "image")
    return PredictJob(image, acts, None if req.goal is None else decode(req.goal, "goal"))


def retrieve_job(req: RetrieveRequest, cfg: CapeConfig, settings: Settings) -> RetrieveJob:
    acts = array(req.actions, "actions", (None, cfg.action_dim))
    _check_horizon(acts.shape[0], cfg)
    check_limit("candidates", len(req.candidates), "max_candidates", settings.max_candidates)
    if req.k > len(req.candidates):
        raise ApiError(422, "invalid_request", f"k={req.k} is more than the {len(req.candidates)} candidates", "k")
    decode = Decoder(settings, cfg)
    image = decode(req.image, "image")
    return RetrieveJob(image, acts, [decode(c, f"candidates.{i}") for i, c in enumerate(req.candidates)], req.k)


def array(rows: Any, field: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Nested lists -> float32 array of `shape` (None = any length >= 1); ragged or misshapen -> 422."""
    try:
        with np.errstate(over="ignore"):  # overflow to inf is reported just below
            out = np.asarray(rows, dtype=np.float32)
    except ValueError as exc:  # ragged nesting
        raise ApiError(422, "invalid_shape", f"{field} is ragged: every row must have the same length",
                       field) from exc
    want = " x ".join("n" if s is None else str(s) for s in shape)
    if out.ndim != len(shape) or any(s is not None and s != g for s, g in zip(shape, out.shape, strict=True)) \
            or 0 in out.shape:
        raise ApiError(422, "invalid_shape", f"{field} has shape {list(out.shape)}, expected {want} "
                       "(the last dimension is the model's action_dim)", field)
    if not np.isfinite(out).all():  # finite float64 values beyond float32's range overflow to inf
        raise ApiError(422, "invalid_request", f"{field} contains values beyond float32's range", field)
    return out


def _check_horizon(horizon: int, cfg: CapeConfig) -> None:
    if horizon > cfg.horizon:
        raise ApiError(422, "limit_exceeded", f"actions have horizon {horizon}, above the model's max horizon "
                       f"{cfg.horizon}", "actions")


def _bounds(req: PlanRequest, action_dim: int) -> BoundsTuple | None:
    if req.bounds is None:
        return None
    low = array(req.bounds.low, "bounds.low", (action_dim,))
    high = array(req.bounds.high, "bounds.high", (action_dim,))
    check_bounds(low, high)  # the one low <= high rule: CapeInputError("bounds") -> 422
    return tuple(low.tolist()), tuple(high.tolist())


def _seed(seed: int | None) -> int:
    """A drawn seed is returned in the answer, so any plan can be reproduced."""
    return secrets.randbelow(2**31) if seed is None else seed
