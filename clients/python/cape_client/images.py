"""Images in the forms a robot has them -> the base64 PNG/JPEG strings the wire carries.

Accepted: numpy arrays (H, W, 3) uint8 (also (H, W) grey and (H, W, 4) RGBA), PIL images, file paths, and
raw PNG/JPEG bytes. PNG/JPEG bytes and files are sent unchanged (re-encoding would only cost time, and for
JPEG lose quality again); everything else is encoded in the client's `image_format`.
A `str` is a file path, never base64: an accidental base64 string must not be read as a path silently,
so it fails with "no such file" instead.
"""

from __future__ import annotations

import base64
import io
import os
from pathlib import Path
from typing import Literal, Union

import numpy as np
from PIL import Image, UnidentifiedImageError

from cape_client.errors import CapeRequestError

ImageFormat = Literal["png", "jpeg"]
ImageLike = Union[np.ndarray, Image.Image, str, os.PathLike, bytes, bytearray, memoryview]  # noqa: UP007

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


def is_png_or_jpeg(data: bytes) -> bool:
    return data.startswith(_PNG_MAGIC) or data.startswith(_JPEG_MAGIC)


def image_bytes(image: ImageLike, fmt: ImageFormat = "png", *, quality: int = 90,
                field: str = "image") -> bytes:
    """Any accepted image -> PNG or JPEG bytes. `field` names the argument in errors."""
    if isinstance(image, bytes | bytearray | memoryview):
        return _from_bytes(bytes(image), fmt, quality, field)
    if isinstance(image, str | os.PathLike):
        return _from_path(Path(image), fmt, quality, field)
    if isinstance(image, Image.Image):
        return _encode(image, fmt, quality)
    if isinstance(image, np.ndarray):
        return _encode(Image.fromarray(_check_array(image, field)), fmt, quality)
    raise CapeRequestError(f"unsupported image type {type(image).__name__}: pass a (H, W, 3) uint8 numpy "
                           "array, a PIL image, a file path or PNG/JPEG bytes", field)


def image_b64(image: ImageLike, fmt: ImageFormat = "png", *, quality: int = 90, field: str = "image") -> str:
    """Any accepted image -> the base64 string of its PNG/JPEG bytes (what the wire contract calls an image)."""
    return base64.b64encode(image_bytes(image, fmt, quality=quality, field=field)).decode("ascii")


def _from_bytes(data: bytes, fmt: ImageFormat, quality: int, field: str) -> bytes:
    if is_png_or_jpeg(data):
        return data
    try:  # another format PIL can read (e.g. BMP from a camera SDK): convert rather than refuse
        with Image.open(io.BytesIO(data)) as im:
            return _encode(im, fmt, quality)
    except (UnidentifiedImageError, OSError) as exc:
        raise CapeRequestError(f"{len(data)} bytes are not a readable image (send PNG or JPEG)", field) from exc


def _from_path(path: Path, fmt: ImageFormat, quality: int, field: str) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CapeRequestError(f"cannot read image file {path}: {exc.strerror or exc}", field) from exc
    return _from_bytes(data, fmt, quality, field)


def _check_array(array: np.ndarray, field: str) -> np.ndarray:
    # Floats are refused rather than guessed at: [0, 1] and [0, 255] conventions both exist.
    if array.dtype != np.uint8:
        raise CapeRequestError(f"image array has dtype {array.dtype}; expected uint8 (H, W, 3) in 0..255", field)
    if array.ndim == 2 or (array.ndim == 3 and array.shape[2] in (3, 4)):
        return np.ascontiguousarray(array)
    raise CapeRequestError(f"image array has shape {list(array.shape)}; expected (H, W, 3) uint8", field)


def _encode(image: Image.Image, fmt: ImageFormat, quality: int) -> bytes:
    buf = io.BytesIO()
    rgb = image if image.mode == "RGB" else image.convert("RGB")  # the server plans on RGB; JPEG has no alpha
    if fmt == "jpeg":
        rgb.save(buf, format="JPEG", quality=quality)
    else:
        rgb.save(buf, format="PNG", compress_level=1)  # fast: camera frames are small, latency matters more
    return buf.getvalue()
