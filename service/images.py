"""Wire images -> uint8 frames, by cape/images.py's one decoding rule, with the server's limits.

The byte limit is checked before the base64 is decoded; `Image.open` reads only the header, so the pixel
limits (per image and per request) are checked before a decompression bomb is expanded. Frames are resized to
the model's input while they are decoded: each full-size image is freed before the next is read.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import re
import threading
from dataclasses import dataclass

import numpy as np

from cape.images import DecodeOptions, ImageError, ImageTooLargeError, PixelBudget, decode_array, decode_image
from service.errors import ApiError

_DATA_URL = re.compile(r"^data:image/[A-Za-z0-9.+-]+;base64,")
_FORMATS = frozenset({"PNG", "JPEG"})  # the wire contract; a multi-picture JPEG (MPO) counts as JPEG
# Full-size images being decoded at once, across all requests (the routes decode in a pool of ~40 threads): each
# holds up to ~10 bytes per pixel while it is decoded (40 MB at 2048²); more at once would not decode faster.
_DECODING = threading.BoundedSemaphore(4)
# Which setting each of cape.images' pixel limits is, for the 413 message.
_PIXEL_SETTINGS = {"image": "max_image_pixels", "request": "max_request_pixels"}


@dataclass(frozen=True)
class ImageLimits:
    """`size`: the model's input side (frames are resized to size x size as they are decoded; None = as stored)."""

    max_bytes: int
    max_pixels: int
    size: int | None = None

    @property
    def options(self) -> DecodeOptions:
        return DecodeOptions(max_pixels=self.max_pixels, size=self.size, formats=_FORMATS)


@dataclass(frozen=True)
class Frame:
    """A decoded camera frame and the sha256 of its encoded bytes (the goal-cache key)."""

    array: np.ndarray  # (h, w, 3) uint8
    digest: str


def decode_b64(text: str, field: str, limits: ImageLimits, budget: PixelBudget | None = None) -> Frame:
    """A base64 PNG/JPEG string (data-URL prefix allowed) -> Frame; 4xx naming `field` otherwise. `budget`: the
    decoded pixels the request has left (max_request_pixels)."""
    payload = _DATA_URL.sub("", text, count=1)
    # base64 is 4/3 of the bytes: reject an oversized string before spending memory on decoding it.
    if len(payload) > 4 * (limits.max_bytes // 3 + 1) + 4:
        raise _too_large(field, f"about {len(payload) * 3 // 4} bytes", f"max_image_bytes={limits.max_bytes}")
    try:
        raw = base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ApiError(422, "invalid_image", f"{field}: not valid base64 ({exc})", field) from exc
    return decode_bytes(raw, field, limits, budget)


def decode_bytes(raw: bytes, field: str, limits: ImageLimits, budget: PixelBudget | None = None) -> Frame:
    """PNG/JPEG bytes -> Frame, checking bytes, format and pixel counts before decoding the pixels."""
    if len(raw) > limits.max_bytes:
        raise _too_large(field, f"{len(raw)} bytes", f"max_image_bytes={limits.max_bytes}")
    try:
        with _DECODING:
            array = decode_image(raw, field, limits.options, budget)
    except ImageTooLargeError as exc:
        raise _too_large(field, exc.got, f"{_PIXEL_SETTINGS[exc.limit]}={exc.allowed}") from exc
    except ImageError as exc:
        raise ApiError(422, "invalid_image", str(exc), field) from exc
    return Frame(array, hashlib.sha256(raw).hexdigest())


def decode_frame(array: object, field: str, limits: ImageLimits, budget: PixelBudget | None = None) -> Frame:
    """An (h, w, 3) uint8 array -> Frame (the digest covers its shape and pixels); 4xx naming `field`."""
    try:
        frame = decode_array(array, field, limits.options, budget)
    except ImageTooLargeError as exc:
        raise _too_large(field, exc.got, f"{_PIXEL_SETTINGS[exc.limit]}={exc.allowed}") from exc
    except ImageError as exc:
        raise ApiError(422, "invalid_image", str(exc), field) from exc
    digest = hashlib.sha256(repr(np.shape(array)).encode())
    digest.update(np.ascontiguousarray(array).data)  # the goal cache's key: the pixels as sent
    return Frame(frame, digest.hexdigest())


def _too_large(field: str, got: str, limit: str) -> ApiError:
    return ApiError(413, "image_too_large", f"{field}: image of {got} exceeds the server limit {limit}", field)
