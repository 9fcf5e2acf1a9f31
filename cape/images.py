"""Image files -> camera frames, for the commands that plan from files on disk (`cape plan`).

The server decodes uploaded bytes with its own limits (service/images.py); this is the local-file side.
Like the server, it takes the pixels as stored: EXIF orientation is not applied.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from cape.errors import CapeInputError

if TYPE_CHECKING:
    from PIL.Image import Image as PILImage

MAX_PIXELS = 50_000_000  # a camera frame is far smaller; above this a file is a mistake or a bomb
# Modes that convert("RGB") maps faithfully; 16/32-bit integer and float pixels it clips or blackens.
_EIGHT_BIT = {"1", "L", "LA", "La", "P", "PA", "RGB", "RGBA", "RGBa", "RGBX", "CMYK", "YCbCr", "LAB", "HSV"}


def read_frame(path: str | Path, *, max_pixels: int = MAX_PIXELS) -> torch.Tensor:
    """A still image file (PNG, JPEG, any format Pillow reads) -> (h, w, 3) uint8, alpha dropped.

    Raises FileNotFoundError for a missing file and CapeInputError, naming the file, for anything else
    that is not one 8-bit frame of at most `max_pixels` pixels (checked before the pixels are decoded).
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"image file {path} does not exist")
    if not path.is_file():
        raise CapeInputError(f"{path}: not a regular file (give the path of an image file)", "image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # max_pixels decides
            with Image.open(path) as im:
                _check_frame(im, path, max_pixels)
                return torch.from_numpy(np.asarray(im.convert("RGB"), dtype=np.uint8).copy())
    except CapeInputError:
        raise
    except Image.DecompressionBombError as exc:  # Pillow's own ceiling, hit before ours is checked
        raise CapeInputError(f"{path}: more than {2 * Image.MAX_IMAGE_PIXELS} pixels, Pillow's decompression-bomb "
                             "ceiling", "image") from exc
    except UnidentifiedImageError as exc:
        raise CapeInputError(f"{path}: not an image file Pillow can read", "image") from exc
    except (OSError, SyntaxError, ValueError) as exc:  # truncated or corrupt image data
        raise CapeInputError(f"{path}: not a readable image ({exc})", "image") from exc


def _check_frame(im: PILImage, path: Path, max_pixels: int) -> None:
    w, h = im.size
    if w * h > max_pixels:
        raise CapeInputError(f"{path}: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels}", "image")
    frames = getattr(im, "n_frames", 1)
    if frames > 1 and im.format != "MPO":  # a phone's multi-picture JPEG: frame 0 is the photo itself
        raise CapeInputError(f"{path}: {frames} frames (an animation or a multi-page file); give one still "
                             "image", "image")
    if im.mode not in _EIGHT_BIT:
        raise CapeInputError(f"{path}: pixel mode {im.mode} (16/32-bit or float values); save the frame as "
                             "8-bit RGB", "image")
