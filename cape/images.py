"""Image bytes and files -> camera frames: the one decoding rule of `cape plan` and the server.

The server (service/images.py) calls `decode_image` with its own limits and maps the errors to 4xx answers;
`cape plan` calls `read_frame`. The SDK (clients/python/cape_client/images.py) keeps a torch-free copy of the
same rules, and tests/support/image_cases.py runs one table of files against all three. The rules:

- one still picture: animations and multi-page files are refused; a phone's multi-picture JPEG (MPO) is read
  as its primary picture (frame 0, the photo itself);
- EXIF orientation is applied (ImageOps.exif_transpose): a phone's portrait photo is planned on upright;
- every 8-bit mode (1-bit, grey, palette, RGBA...) becomes RGB, alpha dropped; 16-bit grey keeps its high
  byte, as Pillow itself reads 16-bit RGB PNGs (`convert("RGB")` would clip it to white); 32-bit integer and
  float pixels are refused: their range is unknown, any guess could plan on the wrong picture silently;
- the pixel count is checked from the header before the pixels are decoded (decompression bombs), and a
  truncated or corrupt file is refused.

With `size`, a frame more than `EARLY_RESIZE` times the model's input on a side (and over
`EARLY_RESIZE_MIN` px) is resized to size x size while it is decoded (JPEG decodes at 1/2, 1/4 or 1/8 scale
via `Image.draft` first), so a request's memory is its small frames, not its full-size images; smaller
frames are kept as stored, and the model resizes them as it does in-process.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from cape.errors import CapeInputError

if TYPE_CHECKING:
    from PIL.Image import Image as PILImage

MAX_PIXELS = 50_000_000  # a camera frame is far smaller; above this a file is a mistake or a bomb
# Modes that convert("RGB") maps faithfully.
EIGHT_BIT = frozenset({"1", "L", "LA", "La", "P", "PA", "RGB", "RGBA", "RGBa", "RGBX", "CMYK", "YCbCr", "LAB",
                       "HSV"})
SIXTEEN_BIT = frozenset({"I;16", "I;16B", "I;16L", "I;16N"})  # grey; 16-bit RGB(A) PNGs open as 8-bit modes
_JPEG = frozenset({"JPEG", "MPO"})  # MPO: a JPEG followed by more pictures


class ImageError(CapeInputError):
    """An image file or upload that is not one decodable still frame; the message names it and the fix."""


class ImageTooLargeError(ImageError):
    """More pixels than a limit allows: `got` says how many, `limit` which limit ("image": per image,
    "request": a PixelBudget) and `allowed` its value."""

    def __init__(self, message: str, field: str | None, *, got: str, limit: str, allowed: int) -> None:
        super().__init__(message, field)
        self.got, self.limit, self.allowed = got, limit, allowed


@dataclass(frozen=True)
class DecodeOptions:
    """`formats`: Pillow format names accepted (None = any Pillow reads; MPO counts as JPEG). `size`: resize to
    size x size while decoding (None = keep the stored size)."""

    max_pixels: int = MAX_PIXELS
    size: int | None = None
    formats: frozenset[str] | None = None

    def __post_init__(self) -> None:
        if self.max_pixels < 1 or (self.size is not None and self.size < 1):
            raise ValueError(f"max_pixels={self.max_pixels} and size={self.size} must be >= 1")


class PixelBudget:
    """The pixels one request may still decode, counted from each image's header before its pixels are."""

    def __init__(self, limit: int) -> None:
        self.limit, self.used = limit, 0

    def charge(self, pixels: int, name: str) -> None:
        if self.used + pixels > self.limit:
            got = f"{pixels} pixels on top of the request's {self.used}"
            raise ImageTooLargeError(f"{name}: {got} exceeds the request limit of {self.limit} decoded pixels",
                                     name, got=got, limit="request", allowed=self.limit)
        self.used += pixels


def read_frame(path: str | Path, *, max_pixels: int = MAX_PIXELS) -> torch.Tensor:
    """A still image file (PNG, JPEG, any format Pillow reads) -> (h, w, 3) uint8 at its stored size.

    Raises FileNotFoundError for a missing file and ImageError (a CapeInputError), naming the file, for
    anything the rules above refuse.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"image file {path} does not exist")
    if not path.is_file():
        raise ImageError(f"{path}: not a regular file (give the path of an image file)", "image")
    return torch.from_numpy(decode_image(path, str(path), DecodeOptions(max_pixels=max_pixels), field="image"))


def decode_image(source: bytes | Path, name: str, options: DecodeOptions = DecodeOptions(),
                 budget: PixelBudget | None = None, field: str | None = None) -> np.ndarray:
    """Image bytes or a file -> (h, w, 3) uint8 RGB, by the rules above. `name` starts every error message
    (a file path, a request field); `field` is the error's field (default: `name`)."""
    from PIL import Image, UnidentifiedImageError

    field = name if field is None else field
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # max_pixels decides
            warnings.simplefilter("ignore", UserWarning)  # corrupt EXIF: skipped by Pillow, not a log line per image
            with Image.open(io.BytesIO(source) if isinstance(source, bytes) else source) as im:
                return _decode(im, name, field, options, budget)
    except ImageError:
        raise
    except Image.DecompressionBombError as exc:  # Pillow's own ceiling, hit in open() before ours is checked
        got = f"more than {2 * Image.MAX_IMAGE_PIXELS} pixels"
        raise ImageTooLargeError(f"{name}: {got}, Pillow's decompression-bomb ceiling", field, got=got,
                                 limit="image", allowed=options.max_pixels) from exc
    except UnidentifiedImageError as exc:
        raise ImageError(f"{name}: not an image file Pillow can read", field) from exc
    except (OSError, SyntaxError, ValueError) as exc:  # truncated or corrupt image data
        raise ImageError(f"{name}: not a readable image ({exc})", field) from exc


# Frames with a side above EARLY_RESIZE x the model's input (and above EARLY_RESIZE_MIN px) are resized while
# decoded; smaller ones are kept as stored: at most 1,024 x 256² kept pixels for the demo's 64 px input.
EARLY_RESIZE = 4
EARLY_RESIZE_MIN = 128


def _decode(im: PILImage, name: str, field: str, options: DecodeOptions, budget: PixelBudget | None) -> np.ndarray:
    """The header checks, then the pixels: draft (JPEG), load, upright, 8-bit RGB, resized."""
    from PIL import ImageOps

    wide = check_header(im, name, field, options.max_pixels, options.formats)
    if budget is not None:
        budget.charge(im.size[0] * im.size[1], name)
    # Only frames far above the model's input are shrunk here: smaller ones reach the model as stored, so
    # the server plans on exactly the pixels in-process planning (`cape eval mpc`, `cape plan`) sees.
    shrink = _shrinks(im.size, options)
    if shrink and im.format in _JPEG:
        im.draft(im.mode, (options.size, options.size))  # DCT scaling: at least size x size, far fewer pixels
    im.load()  # a truncated file fails here
    ImageOps.exif_transpose(im, in_place=True)
    rgb = to_rgb(im, wide)
    if shrink:
        rgb = _resized(rgb, options.size)
    return np.asarray(rgb, dtype=np.uint8).copy()


def decode_array(frame: object, name: str, options: DecodeOptions = DecodeOptions(),
                 budget: PixelBudget | None = None) -> np.ndarray:
    """An (h, w, 3) uint8 RGB array (an openpi observation's camera frame) -> a frame by the same limits and
    the same early resize as an encoded image; anything else is refused with what was expected."""
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        got = (f"{frame.dtype} array of shape {list(frame.shape)}" if isinstance(frame, np.ndarray)
               else type(frame).__name__)
        raise ImageError(f"{name}: {got}; send an (h, w, 3) uint8 RGB array (HWC), or PNG/JPEG bytes", name)
    h, w = frame.shape[:2]
    if h * w > options.max_pixels:
        got = f"{w}x{h} = {w * h} pixels"
        raise ImageTooLargeError(f"{name}: {got} exceeds the limit of {options.max_pixels}", name, got=got,
                                 limit="image", allowed=options.max_pixels)
    if 0 in (h, w):
        raise ImageError(f"{name}: an empty {h}x{w} array; send a camera frame", name)
    if budget is not None:
        budget.charge(h * w, name)
    if not _shrinks((w, h), options):
        return np.ascontiguousarray(frame)
    from PIL import Image

    return np.asarray(_resized(Image.fromarray(frame), options.size), dtype=np.uint8).copy()


def _shrinks(size: tuple[int, int], options: DecodeOptions) -> bool:
    """(w, h) -> whether the frame is resized while it is decoded (module docstring: EARLY_RESIZE)."""
    return options.size is not None and max(size) > max(EARLY_RESIZE * options.size, EARLY_RESIZE_MIN)


def check_header(im: PILImage, name: str, field: str, max_pixels: int, formats: frozenset[str] | None) -> bool:
    """Format, size, frames and mode from the header alone; True when the pixels are 16-bit grey."""
    fmt = "JPEG" if im.format == "MPO" else im.format
    if formats is not None and fmt not in formats:
        raise ImageError(f"{name}: {im.format} images are not accepted; send {' or '.join(sorted(formats))}", field)
    w, h = im.size
    if w * h > max_pixels:
        got = f"{w}x{h} = {w * h} pixels"
        raise ImageTooLargeError(f"{name}: {got} exceeds the limit of {max_pixels}", field, got=got, limit="image",
                                  allowed=max_pixels)
    frames = getattr(im, "n_frames", 1)
    if frames > 1 and im.format != "MPO":
        raise ImageError(f"{name}: {frames} frames (an animation or a multi-page file); give one still image",
                         field)
    # Older Pillows open 16-bit grey PNGs as "I"; PNG holds no 32-bit integers, so "I" from a PNG is 16-bit.
    if im.mode in SIXTEEN_BIT or (im.mode == "I" and im.format == "PNG"):
        return True
    if im.mode not in EIGHT_BIT:
        raise ImageError(f"{name}: pixel mode {im.mode} (32-bit integer or float values of unknown range); save "
                         "the frame as 8-bit RGB", field)
    return False


def to_rgb(im: PILImage, wide: bool) -> PILImage:
    """8-bit RGB. 16-bit grey keeps its high byte (v >> 8), as Pillow reads 16-bit RGB PNGs."""
    from PIL import Image

    if wide:
        high = (np.asarray(im).astype(np.uint32) >> 8).astype(np.uint8)
        return Image.fromarray(high).convert("RGB")
    return im if im.mode == "RGB" else im.convert("RGB")


def _resized(rgb: PILImage, size: int) -> PILImage:
    """Antialiased bilinear, as `CapeModel.preprocess` and training's `resize_frames` resize (aspect not kept)."""
    from PIL import Image

    return rgb.resize((size, size), Image.Resampling.BILINEAR)
