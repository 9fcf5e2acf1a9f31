"""openpi's websocket policy protocol, as openpi-client 0.1.2 speaks it: msgpack messages with numpy arrays.

One binary frame per message. An array is the map {b"__ndarray__": True, b"data": bytes, b"dtype": str,
b"shape": [...]}, a numpy scalar {b"__npgeneric__": True, b"data": x, b"dtype": str}. The server sends its
metadata first (the model card of /v1/info), then one answer per observation; an error is a text frame.

Decoding is strict where openpi's own is not (it hands any dtype and shape to np.ndarray): numeric dtypes
only, data whose length matches dtype x shape, at most `MAX_DIMS` dimensions, and msgpack's containers
bounded, so a message's decoded size stays near its size on the wire and nothing in it runs code.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
from cape_client import wire
from pydantic import ConfigDict, Field, ValidationError

from service.errors import ApiError, validation_api_error

__all__ = ["OpenpiPlanRequest", "answer_message", "observation", "pack", "unpack"]

MAX_DIMS = 4
# numpy dtype strings (dtype.str) an observation may carry: booleans, integers and floats, either byte order
_DTYPES = frozenset(f"{order}{kind}{size}" for order in "<>|" for kind in "uif" for size in (1, 2, 4, 8)) | {"|b1"}
_MAX_CONTAINER = 4096  # list items or map keys: the longest legal field (a prefix, warm start) is far shorter
_NESTED = ("prefix", "warm_start")  # fields an array may carry as nested lists (images stay arrays)


class OpenpiPlanRequest(wire.PlanRequest):
    """/v1/plan's request, with the images as openpi sends them: (h, w, 3) uint8 arrays or PNG/JPEG bytes (a
    base64 string still works). service.validation.Decoder decodes each kind."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    image: np.ndarray | bytes | wire.Image = Field(description="the current camera frame")
    goal: np.ndarray | bytes | wire.Image = Field(description="the goal image")


def unpack(message: bytes) -> dict[str, Any]:
    """A binary frame -> the observation dict; 400 `malformed_message` saying what is wrong."""
    try:
        obj = msgpack.unpackb(message, object_hook=_decode_numpy, raw=False, strict_map_key=True,
                              max_array_len=_MAX_CONTAINER, max_map_len=_MAX_CONTAINER, max_ext_len=0,
                              max_str_len=len(message), max_bin_len=len(message))
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise _malformed(f"not a msgpack-numpy message ({exc})") from exc
    if not isinstance(obj, dict):
        raise _malformed(f"the message is a {type(obj).__name__}; send a dict (openpi's observation)")
    return obj


def _decode_numpy(obj: dict[Any, Any]) -> Any:
    """msgpack's object hook: openpi's array and scalar maps -> numpy, checked; other maps unchanged."""
    if b"__ndarray__" in obj:
        return _array(obj)
    if b"__npgeneric__" in obj:
        dtype = _dtype(obj.get(b"dtype"))
        value = obj.get(b"data")
        if not isinstance(value, bool | int | float):
            raise ValueError(f"a numpy scalar's data is {type(value).__name__}, expected a number")
        return dtype.type(value)
    return obj


def _array(obj: dict[Any, Any]) -> np.ndarray:
    data, shape, dtype = obj.get(b"data"), obj.get(b"shape"), _dtype(obj.get(b"dtype"))
    if not isinstance(data, bytes):
        raise ValueError(f"an array's data is {type(data).__name__}, expected bytes")
    if not isinstance(shape, list | tuple) or len(shape) > MAX_DIMS or \
            not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise ValueError(f"an array's shape is {shape!r}, expected at most {MAX_DIMS} sizes >= 0")
    if math.prod(shape) * dtype.itemsize != len(data):
        raise ValueError(f"an array of shape {list(shape)} and dtype {dtype.str} needs "
                         f"{math.prod(shape) * dtype.itemsize} bytes, its data has {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _dtype(name: Any) -> np.dtype:
    if name not in _DTYPES:
        raise ValueError(f"dtype {name!r} is not accepted; send bool, integer or float arrays")
    return np.dtype(name)


def observation(obs: dict[str, Any], model: str | None) -> OpenpiPlanRequest:
    """The observation dict -> a plan request (`model`: the connection's ?model=, unless the message names one);
    422 naming the field."""
    fields = {k: _plain(k, v) for k, v in obs.items()}
    if model is not None:
        fields.setdefault("model", model)
    try:
        return OpenpiPlanRequest.model_validate(fields)
    except ValidationError as exc:
        raise validation_api_error(exc.errors()) from exc


def _plain(key: str, value: Any) -> Any:
    """Arrays in plan fields become the lists /v1/plan's model reads; images stay arrays or bytes."""
    if key in _NESTED and isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def answer_message(result: wire.PlanResponse) -> dict[str, Any]:
    """A plan's answer as openpi clients read it: `actions` (steps, A) float32, first of all."""
    return {"actions": np.asarray(result.actions, np.float32), "plan": np.asarray(result.plan, np.float32),
            "cost": result.cost, "costs": np.asarray(result.costs, np.float32), "timing_ms": result.timing_ms,
            "seed": result.seed, "horizon": result.horizon, "batch_size": result.batch_size}


def pack(obj: Any) -> bytes:
    """msgpack with numpy arrays as openpi-client's unpacker reads them."""
    return msgpack.packb(obj, default=_encode_numpy)


def _encode_numpy(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__} over the openpi protocol")


def _malformed(message: str) -> ApiError:
    return ApiError(400, "malformed_message", message, "message")
