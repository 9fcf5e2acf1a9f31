"""The checks that turn wire requests into jobs (service.jobs): server limits, shapes, images, bounds, seeds.

Each check raises an `ApiError` that names the field and the limit, so a client mistake is a 4xx before any
work is queued and never reaches the worker as a 500.
"""

from __future__ import annotations

import secrets
from typing import Any

import numpy as np
from cape_client.wire import ActionBounds

from cape.bounds import check_bounds
from cape.config import CapeConfig
from cape.images import PixelBudget
from service.errors import ApiError
from service.images import Frame, ImageLimits, decode_b64, decode_bytes, decode_frame
from service.settings import Settings

BoundsTuple = tuple[tuple[float, ...], tuple[float, ...]]


def limits(settings: Settings, cfg: CapeConfig) -> ImageLimits:
    """The per-image limits; frames are resized to the model's image_size as they are decoded."""
    return ImageLimits(settings.max_image_bytes, settings.max_image_pixels, cfg.image_size)


class Decoder:
    """Decodes the images of one request: per-image limits, and max_request_pixels over all of them."""

    def __init__(self, settings: Settings, cfg: CapeConfig) -> None:
        self.limits, self.budget = limits(settings, cfg), PixelBudget(settings.max_request_pixels)

    def __call__(self, image: str | bytes | np.ndarray, field: str) -> Frame:
        """A base64 string (the JSON wire), raw PNG/JPEG bytes or an (h, w, 3) uint8 array (openpi's wire)."""
        if isinstance(image, str):
            return decode_b64(image, field, self.limits, self.budget)
        if isinstance(image, bytes):
            return decode_bytes(image, field, self.limits, self.budget)
        return decode_frame(image, field, self.limits, self.budget)


def json_values_limit(settings: Settings, cfgs: list[CapeConfig]) -> int:
    """The most JSON values any legal request body holds: /v1/predict's N x H x A actions at their limits, for
    the widest served model, plus room for the keys, the image lists, bounds and a warm start."""
    actions = max(settings.max_samples * cfg.horizon * cfg.action_dim for cfg in cfgs)
    return actions + max(settings.max_images, settings.max_candidates) + 4096


def check_json_values(raw: bytes | str, limit: int, field: str) -> None:
    """Refuse JSON text with more than `limit` values before parsing it: a value after the first in a list or
    object follows a comma, so the count of commas bounds them (a C-speed scan; parsing and validating
    millions of tiny numbers would take seconds and gigabytes)."""
    commas = raw.count(b"," if isinstance(raw, bytes) else ",")
    if commas > limit:
        raise ApiError(413, "too_many_values", f"{field} holds about {commas + 1} JSON values, more than any legal "
                       f"request needs ({limit}: max_samples x horizon x action_dim of /v1/predict, and room for "
                       "the rest); fix: send fewer actions", field)


def check_limit(field: str, value: int, setting: str, limit: int) -> None:
    if value > limit:
        raise ApiError(422, "limit_exceeded", f"{field}={value} exceeds the server limit {setting}={limit}", field)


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


def check_horizon(horizon: int, cfg: CapeConfig) -> None:
    if horizon > cfg.horizon:
        raise ApiError(422, "limit_exceeded", f"actions have horizon {horizon}, above the model's max horizon "
                       f"{cfg.horizon}", "actions")


def bounds_of(bounds: ActionBounds | None, action_dim: int) -> BoundsTuple | None:
    if bounds is None:
        return None
    low = array(bounds.low, "bounds.low", (action_dim,))
    high = array(bounds.high, "bounds.high", (action_dim,))
    check_bounds(low, high)  # the one low <= high rule: CapeInputError("bounds") -> 422
    return tuple(low.tolist()), tuple(high.tolist())


def prefix_of(rows: Any, cfg: CapeConfig, room: int, bounds: BoundsTuple | None) -> np.ndarray | None:
    """The (P, A) raw prefix: P at most `room` (the space's horizon less H), within the request's bounds (the
    planner checks it against the model's recorded action range when the request has none)."""
    if rows is None:
        return None
    prefix = array(rows, "prefix", (None, cfg.action_dim))
    if len(prefix) > room:
        raise ApiError(422, "limit_exceeded", f"prefix has {len(prefix)} actions, but only {room} fit before the "
                       "plan: prefix + horizon must stay within the model's horizon in the cost space (fix: a "
                       "shorter prefix or horizon; /v1/info `space_horizons`)", "prefix")
    if bounds is not None and ((prefix < np.asarray(bounds[0])) | (prefix > np.asarray(bounds[1]))).any():
        raise ApiError(422, "invalid_request", f"prefix has actions outside the bounds low={list(bounds[0])} "
                       f"high={list(bounds[1])} (fix: send the actions the robot will execute, within them)",
                       "prefix")
    return prefix


def seed_of(seed: int | None) -> int:
    """A drawn seed is returned in the answer, so any plan can be reproduced."""
    return secrets.randbelow(2**31) if seed is None else seed
