"""Wire images -> uint8 frames, with the byte and pixel limits checked BEFORE the full decode.

`Image.open` reads only the header, so `.size` is known before a decompression bomb is expanded.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import io
import re
import warnings
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from service.errors import ApiError

_DATA_URL = re.compile(r"^data:image/[A-Za-z0-9.+-]+;base64,")
_FORMATS = ("PNG", "JPEG")


@dataclass(frozen=True)
class ImageLimits:
    max_bytes: int
    max_pixels: int


@dataclass(frozen=True)
class Frame:
    """A decoded camera frame and the sha256 of its encoded bytes (the goal-cache key)."""

    array: np.ndarray  # (h, w, 3) uint8
    digest: str


def decode_b64(text: str, field: str, limits: ImageLimits) -> Frame:
    """A base64 PNG/JPEG string (data-URL prefix allowed) -> Frame; 4xx naming `field` otherwise."""
    payload = _DATA_URL.sub("", text, count=1)
    # base64 is 4/3 of the bytes: reject an oversized string before spending memory on decoding it.
    if len(payload) > 4 * (limits.max_bytes // 3 + 1) + 4:
        raise _too_large(field, f"about {len(payload) * 3 // 4} bytes", f"max_image_bytes={limits.max_bytes}")
    try:
        raw = base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ApiError(422, "invalid_image", f"{field}: not valid base64 ({exc})", field) from exc
    return decode_bytes(raw, field, limits)


def decode_bytes(raw: bytes, field: str, limits: ImageLimits) -> Frame:
    """PNG/JPEG bytes -> Frame, checking bytes, format and pixel count before decoding the pixels."""
    if len(raw) > limits.max_bytes:
        raise _too_large(field, f"{len(raw)} bytes", f"max_image_bytes={limits.max_bytes}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own pixel limit decides
            return Frame(_pixels(raw, field, limits), hashlib.sha256(raw).hexdigest())
    except Image.DecompressionBombError as exc:
        raise _too_large(field, "a decompression bomb", f"max_image_pixels={limits.max_pixels}") from exc
    except UnidentifiedImageError as exc:
        raise ApiError(422, "invalid_image", f"{field}: not a PNG or JPEG image", field) from exc
    except (OSError, SyntaxError, ValueError) as exc:  # truncated or corrupt image data
        raise ApiError(422, "invalid_image", f"{field}: not a readable PNG or JPEG image ({exc})", field) from exc


def _pixels(raw: bytes, field: str, limits: ImageLimits) -> np.ndarray:
    with Image.open(io.BytesIO(raw)) as im:
        if im.format not in _FORMATS:
            raise ApiError(422, "invalid_image", f"{field}: {im.format} images are not accepted; send PNG or JPEG",
                           field)
        w, h = im.size
        if w * h > limits.max_pixels:
            raise _too_large(field, f"{w}x{h} = {w * h} pixels", f"max_image_pixels={limits.max_pixels}")
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


def _too_large(field: str, got: str, limit: str) -> ApiError:
    return ApiError(413, "image_too_large", f"{field}: image of {got} exceeds the server limit {limit}", field)


def encode_png(array: np.ndarray) -> bytes:
    """(h, w, 3) uint8 -> PNG bytes (tests, benchmarks and examples)."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(array, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def to_b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")
