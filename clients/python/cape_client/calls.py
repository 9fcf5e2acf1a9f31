"""Requests as data: each SDK method builds a `Call` (method, path, JSON body, answer parser) here, so the
sync and async clients share everything except how the bytes travel.

Bodies are validated with the wire models before sending: a NaN, a negative seed or a typo'd option fails
at once, locally, with the field named (`CapeRequestError`), instead of a round trip later.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from pydantic import BaseModel, TypeAdapter, ValidationError

from cape_client.errors import CapeClientError, CapeRequestError
from cape_client.images import ImageFormat, ImageLike, image_b64, image_bytes
from cape_client.results import PlanResult, PredictResult, RetrievalResult
from cape_client.wire import (
    ActionBounds,
    EncodeRequest,
    EncodeResponse,
    HealthResponse,
    InfoResponse,
    ModelName,
    ModelsResponse,
    PlanRequest,
    PlanResponse,
    PredictRequest,
    PredictResponse,
    RetrieveRequest,
    RetrieveResponse,
)

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)
BoundsLike = ActionBounds | Mapping[str, Any] | tuple[Any, Any]  # what `plan(bounds=...)` takes: `bounds_dict`
Images = Sequence[ImageLike] | np.ndarray | ImageLike


@dataclass(frozen=True)
class Call(Generic[T]):
    method: str
    path: str
    parse: Callable[[bytes, float], T]  # (answer body, client latency ms) -> result
    body: dict[str, Any] | None = None


@dataclass(frozen=True)
class Encoder:
    """How this client turns images into wire strings: the format, and the (height, width) larger images are
    resized to first (the model's frame size; None: sent as they are)."""

    fmt: ImageFormat = "png"
    quality: int = 90
    size: tuple[int, int] | None = None

    def __call__(self, image: ImageLike, field: str) -> str:
        return image_b64(image, self.fmt, quality=self.quality, field=field, size=self.size)

    def bytes(self, image: ImageLike, field: str) -> bytes:
        return image_bytes(image, self.fmt, quality=self.quality, field=field, size=self.size)


def info(model: str | None = None) -> Call[InfoResponse]:
    path = "/v1/info" if model is None else f"/v1/info?model={model}"  # a ModelName needs no URL escaping
    return Call("GET", path, lambda raw, _: parse_model(InfoResponse, raw))


def models() -> Call[ModelsResponse]:
    return Call("GET", "/v1/models", lambda raw, _: parse_model(ModelsResponse, raw))


def model_name(model: str | None) -> str | None:
    """`model` checked against the wire's name rule (CapeRequestError), so a typo fails before any request."""
    if model is None:
        return None
    try:
        return TypeAdapter(ModelName).validate_python(model)
    except ValidationError as exc:
        raise CapeRequestError(f"model: {exc.errors()[0]['msg']}", "model") from None


def health() -> Call[HealthResponse]:
    return Call("GET", "/healthz", lambda raw, _: parse_model(HealthResponse, raw))


def encode(enc: Encoder, images: Images, model: str | None = None) -> Call[np.ndarray]:
    items = image_list(images)
    body = validated(EncodeRequest, {"images": [enc(im, f"images.{i}") for i, im in enumerate(items)],
                                     "model": model})
    return Call("POST", "/v1/encode", _parse_encode, body)


def predict(enc: Encoder, image: ImageLike, actions: Any, goal: ImageLike | None,
            model: str | None = None) -> Call[PredictResult]:
    acts = np.asarray(actions, dtype=np.float64)
    if acts.ndim == 2:  # one (H, A) sequence: the wire wants N x H x A
        acts = acts[None]
    body = validated(PredictRequest, {"image": enc(image, "image"), "actions": acts.tolist(),
                                      "goal": None if goal is None else enc(goal, "goal"), "model": model})
    return Call("POST", "/v1/predict", lambda raw, ms: PredictResult.from_wire(
        parse_model(PredictResponse, raw), ms), body)


def retrieve(enc: Encoder, image: ImageLike, actions: Any, candidates: Images, k: int,
             model: str | None = None) -> Call[RetrievalResult]:
    cands = image_list(candidates)
    body = validated(RetrieveRequest, {"image": enc(image, "image"), "actions": np.asarray(actions).tolist(),
                                       "candidates": [enc(c, f"candidates.{i}") for i, c in enumerate(cands)],
                                       "k": k, "model": model})
    return Call("POST", "/v1/retrieve", lambda raw, ms: RetrievalResult.from_wire(
        parse_model(RetrieveResponse, raw), ms), body)


def plan(enc: Encoder, image: ImageLike, goal: ImageLike, options: Mapping[str, Any]) -> Call[PlanResult]:
    """`options`: the wire's knobs (and `model`); None values are left out."""
    data: dict[str, Any] = {"image": enc(image, "image"), "goal": enc(goal, "goal")}
    data.update({k: plain(v) for k, v in options.items() if v is not None})
    if "bounds" in data:
        data["bounds"] = bounds_dict(data["bounds"])
    return Call("POST", "/v1/plan", lambda raw, ms: PlanResult.from_wire(parse_model(PlanResponse, raw), ms),
                validated(PlanRequest, data))


def image_list(images: Images) -> list[ImageLike]:
    """A list/tuple of images, an (n, H, W, 3) batch array, or one image -> a list of images."""
    if isinstance(images, list | tuple):
        return list(images)
    if isinstance(images, np.ndarray) and images.ndim == 4:
        return list(images)
    return [images]  # type: ignore[list-item]


def plain(value: Any) -> Any:
    """numpy arrays and scalars -> lists and Python numbers (what JSON and pydantic take)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def bounds_dict(bounds: Any) -> Any:
    """ActionBounds, {"low", "high"} or (low, high) -> {"low": [...], "high": [...]}."""
    if isinstance(bounds, ActionBounds):
        return bounds.model_dump()
    if isinstance(bounds, tuple | list) and len(bounds) == 2:
        return {"low": plain(np.asarray(bounds[0])), "high": plain(np.asarray(bounds[1]))}
    if isinstance(bounds, Mapping):
        return {k: plain(np.asarray(v)) for k, v in bounds.items()}
    return bounds  # let the wire model say what is wrong with it


def validated(model: type[BaseModel], data: dict[str, Any]) -> dict[str, Any]:
    """Check `data` against the wire model; the JSON body it will be sent as (unset options left out)."""
    try:
        return model.model_validate(data).model_dump(mode="json", exclude_none=True)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or None
        raise CapeRequestError(f"{field}: {err['msg']}", field) from None


def parse_model(model: type[M], raw: bytes) -> M:
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:  # a server of another contract version, or a proxy's page
        raise CapeClientError(f"unexpected answer from the server for {model.__name__}: {exc.errors()[0]['msg']} "
                        f"(body starts {raw[:120]!r})") from None


def _parse_encode(raw: bytes, _: float) -> np.ndarray:
    return np.asarray(parse_model(EncodeResponse, raw).embeddings, dtype=np.float32)
