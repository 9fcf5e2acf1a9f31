"""Images in the forms robot code holds them -> the base64 PNG/JPEG strings the wire carries.

Accepted:
- arrays: numpy arrays and anything with `__array__` (a torch tensor on the CPU, read without importing
  torch), in HWC `(H, W, C)` or CHW `(C, H, W)` layout with C = 3 (RGB), 4 (RGBA) or 1 (grey), or `(H, W)`
  grey; a batch of one `(1, H, W, C)` / `(1, C, H, W)` is unwrapped. dtype uint8 (0..255) or float in
  [0, 1] (a LeRobot item: float32 CHW), converted as round(x * 255). HWC is read first when both fit.
- PIL images, file paths, and raw PNG/JPEG bytes.
Anything else is refused with a `CapeRequestError` that names the shape and dtype it got (NaN/inf, floats
outside [0, 1], other dtypes, batches of more than one, other channel counts, empty arrays): a guess such as
"floats are 0..255" or "take the first image of the batch" would plan on the wrong picture silently.
Bytes and files are decoded by the server's rules first (cape/images.py; this is their torch-free copy, and
tests/support/image_cases.py checks all three paths against one table): one still picture (animations refused,
a phone's multi-picture JPEG read as its primary picture), EXIF orientation applied, 16-bit grey scaled to
8 bits (its high byte, never clipped to white), 32-bit integer and float pixels refused, at most MAX_PIXELS
pixels (checked from the header), truncated files refused. PNG/JPEG files that pass are sent unchanged
(re-encoding would only cost time, and for JPEG lose quality again; the server applies the same rules);
16-bit ones and every other format are sent as their decoded 8-bit RGB, encoded in the client's `image_format`.
A `str` is a file path, never base64: an accidental base64 string must not be read as a path silently,
so it fails with "no such file" instead.
"""

from __future__ import annotations

import base64
import io
import os
import warnings
from pathlib import Path
from typing import Any, Literal, NoReturn, Protocol, Union

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from cape_client.errors import CapeRequestError


class SupportsArray(Protocol):
    """Anything numpy can read as an array: a torch tensor, a JAX array, an xarray..."""

    def __array__(self, *args: Any, **kwargs: Any) -> np.ndarray: ...


ImageFormat = Literal["png", "jpeg"]
ImageLike = Union[np.ndarray, SupportsArray, Image.Image, str, os.PathLike, bytes, bytearray, memoryview]  # noqa: UP007

ACCEPTED = ("accepted: (H, W, 3) or (3, H, W) arrays (also 4 = RGBA or 1 = grey channels, (H, W) grey, and a "
            "batch of one) of uint8 0..255 or float 0..1; PIL images; file paths; PNG/JPEG bytes")
_CHANNELS = (1, 3, 4)
MAX_PIXELS = 50_000_000  # cape.images.MAX_PIXELS: above this a file is a mistake or a bomb
# The decoding rules' modes, as cape/images.py: convert("RGB") maps EIGHT_BIT faithfully; 16-bit grey keeps its
# high byte; other modes (32-bit integer, float) have no known range and are refused.
_EIGHT_BIT = frozenset({"1", "L", "LA", "La", "P", "PA", "RGB", "RGBA", "RGBa", "RGBX", "CMYK", "YCbCr", "LAB",
                        "HSV"})
_SIXTEEN_BIT = frozenset({"I;16", "I;16B", "I;16L", "I;16N"})
_WIRE = frozenset({"PNG", "JPEG", "MPO"})  # what the server reads as sent (MPO: a JPEG followed by more pictures)


def image_bytes(image: ImageLike, fmt: ImageFormat = "png", *, quality: int = 90, field: str = "image",
                size: tuple[int, int] | None = None) -> bytes:
    """Any accepted image -> PNG or JPEG bytes. `field` names the argument in errors. `size` (height, width):
    an image larger than it in either side is first resized to it (antialiased bilinear, as the server and
    the training data resize), so a 1080p camera frame travels as the few kB the model reads."""
    if isinstance(image, bytes | bytearray | memoryview):
        return _from_bytes(bytes(image), fmt, quality, field, size)
    if isinstance(image, str | os.PathLike):
        return _from_path(Path(image), fmt, quality, field, size)
    if isinstance(image, Image.Image):  # the same mode rules as a file's
        return _encode(_fit(_to_rgb(image, _check_header(image, field)), size), fmt, quality)
    return _encode(_fit(Image.fromarray(image_array(image, field)), size), fmt, quality)


def image_b64(image: ImageLike, fmt: ImageFormat = "png", *, quality: int = 90, field: str = "image",
              size: tuple[int, int] | None = None) -> str:
    """Any accepted image -> the base64 string of its PNG/JPEG bytes (what the wire contract calls an image)."""
    return base64.b64encode(image_bytes(image, fmt, quality=quality, field=field, size=size)).decode("ascii")


def _fit(image: Image.Image, size: tuple[int, int] | None) -> Image.Image:
    """`image` resized to `size` (height, width) when it is larger in either side; else as it is."""
    if size is None or not _larger(image.size, size):
        return image
    return image.resize((size[1], size[0]), Image.Resampling.BILINEAR)


def _larger(wh: tuple[int, int], size: tuple[int, int]) -> bool:
    return wh[0] > size[1] or wh[1] > size[0]


def image_array(image: np.ndarray | SupportsArray, field: str = "image") -> np.ndarray:
    """An accepted array (any layout, dtype and batch of one above) -> (H, W) or (H, W, 3|4) uint8."""
    array = _as_numpy(image, field)
    _refuse_if(array.size == 0, array, "it is empty", field)
    return _to_uint8(_to_hwc(_unbatch(array, field), field), field)


def _as_numpy(image: Any, field: str) -> np.ndarray:
    if isinstance(image, np.ndarray):
        return image
    if not hasattr(image, "__array__"):
        raise CapeRequestError(f"unsupported image type {type(image).__name__}; {ACCEPTED}", field)
    try:  # a tensor on a GPU, or one that requires grad, refuses: say how to hand it over
        return np.asarray(image)
    except (TypeError, RuntimeError, ValueError) as exc:
        raise CapeRequestError(f"cannot read {type(image).__name__} as an array ({exc}); pass a CPU array, "
                               f"e.g. tensor.detach().cpu(); {ACCEPTED}", field) from exc


def _unbatch(array: np.ndarray, field: str) -> np.ndarray:
    if array.ndim == 4:
        _refuse_if(array.shape[0] != 1, array, f"it is a batch of {array.shape[0]}: pass one image at a time", field)
        return array[0]
    return array


def _to_hwc(array: np.ndarray, field: str) -> np.ndarray:
    if array.ndim == 2:
        return array
    _refuse_if(array.ndim != 3, array, f"it has {array.ndim} dimensions", field)
    if array.shape[2] in _CHANNELS:  # HWC first: the layout of cameras, OpenCV and PIL
        hwc = array
    elif array.shape[0] in _CHANNELS:  # CHW: torch and LeRobot
        hwc = np.moveaxis(array, 0, 2)
    else:
        _refuse(array, f"neither its first nor its last axis is {'/'.join(map(str, _CHANNELS))} channels", field)
    return hwc[:, :, 0] if hwc.shape[2] == 1 else hwc


def _to_uint8(array: np.ndarray, field: str) -> np.ndarray:
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array)
    _refuse_if(not np.issubdtype(array.dtype, np.floating), array, "its dtype is neither uint8 nor float", field)
    values = array.astype(np.float64)
    _refuse_if(not np.isfinite(values).all(), array, "it holds NaN or infinite values", field)
    low, high = float(values.min()), float(values.max())
    _refuse_if(low < 0.0 or high > 1.0, array, f"its values span [{low:g}, {high:g}], not [0, 1] (floats in 0..255: "
               "divide by 255 or cast to uint8)", field)
    return np.rint(values * 255.0).astype(np.uint8)  # round(x * 255): uint8 -> /255 -> back is exact


def _refuse_if(condition: bool, array: np.ndarray, why: str, field: str) -> None:
    if condition:
        _refuse(array, why, field)


def _refuse(array: np.ndarray, why: str, field: str) -> NoReturn:
    raise CapeRequestError(f"image array of shape {list(array.shape)} and dtype {array.dtype}: {why}; {ACCEPTED}",
                           field)


def _from_bytes(data: bytes, fmt: ImageFormat, quality: int, field: str,
                size: tuple[int, int] | None = None) -> bytes:
    """Decoded by the server's rules: refused here as the server would, sent as is when the server reads it so."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # MAX_PIXELS decides
            warnings.simplefilter("ignore", UserWarning)  # corrupt EXIF: skipped by Pillow, not a log line per image
            with Image.open(io.BytesIO(data)) as im:
                wide = _check_header(im, field)
                im.load()  # a truncated file fails here
                if im.format in _WIRE and not wide and not (size and _larger(im.size, size)):
                    return data
                ImageOps.exif_transpose(im, in_place=True)
                return _encode(_fit(_to_rgb(im, wide), size), fmt, quality)
    except CapeRequestError:  # one of the rules (a ValueError too)
        raise
    except Image.DecompressionBombError as exc:
        raise CapeRequestError(f"more than {2 * Image.MAX_IMAGE_PIXELS} pixels, Pillow's decompression-bomb "
                               "ceiling", field) from exc
    except UnidentifiedImageError as exc:
        raise CapeRequestError(f"{len(data)} bytes are not a readable image (not an image file Pillow can "
                               "read; send PNG or JPEG)", field) from exc
    except (OSError, SyntaxError, ValueError) as exc:  # truncated or corrupt image data
        raise CapeRequestError(f"not a readable image ({exc})", field) from exc


def _check_header(im: Image.Image, field: str) -> bool:
    """cape.images.check_header's rules, from the header alone; True when the pixels are 16-bit grey."""
    w, h = im.size
    if w * h > MAX_PIXELS:
        raise CapeRequestError(f"{w}x{h} = {w * h} pixels exceeds the limit of {MAX_PIXELS}", field)
    frames = getattr(im, "n_frames", 1)
    if frames > 1 and im.format != "MPO":  # a phone's multi-picture JPEG: frame 0 is the photo itself
        raise CapeRequestError(f"{frames} frames (an animation or a multi-page file); give one still image", field)
    if im.mode in _SIXTEEN_BIT or (im.mode == "I" and im.format == "PNG"):  # older Pillows: 16-bit PNG as "I"
        return True
    if im.mode not in _EIGHT_BIT:
        raise CapeRequestError(f"pixel mode {im.mode} (32-bit integer or float values of unknown range); save the "
                               "frame as 8-bit RGB", field)
    return False


def _to_rgb(im: Image.Image, wide: bool) -> Image.Image:
    """8-bit RGB; 16-bit grey keeps its high byte (v >> 8), as Pillow reads 16-bit RGB PNGs."""
    if wide:
        return Image.fromarray((np.asarray(im).astype(np.uint32) >> 8).astype(np.uint8)).convert("RGB")
    return im if im.mode == "RGB" else im.convert("RGB")


def _from_path(path: Path, fmt: ImageFormat, quality: int, field: str,
               size: tuple[int, int] | None = None) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CapeRequestError(f"cannot read image file {path}: {exc.strerror or exc}", field) from exc
    return _from_bytes(data, fmt, quality, field, size)


def _encode(image: Image.Image, fmt: ImageFormat, quality: int) -> bytes:
    buf = io.BytesIO()
    rgb = image if image.mode == "RGB" else image.convert("RGB")  # the server plans on RGB; JPEG has no alpha
    if fmt == "jpeg":
        rgb.save(buf, format="JPEG", quality=quality)
    else:
        rgb.save(buf, format="PNG", compress_level=1)  # fast: camera frames are small, latency matters more
    return buf.getvalue()
