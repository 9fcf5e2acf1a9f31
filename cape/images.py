"""Image files -> camera frames, for the commands that plan from files on disk (`cape plan`).

The server decodes uploaded bytes with its own limits (service/images.py); this is the local-file side.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from cape.errors import CapeInputError

MAX_PIXELS = 50_000_000  # a camera frame is far smaller; above this a file is a mistake or a bomb


def read_frame(path: str | Path, *, max_pixels: int = MAX_PIXELS) -> torch.Tensor:
    """An image file (PNG, JPEG, any still format Pillow reads) -> (h, w, 3) uint8, alpha dropped.

    Raises FileNotFoundError for a missing file and CapeInputError (naming the file) for one that is not a
    readable image or has more than `max_pixels` pixels; the size is checked before the pixels are decoded.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file {path} does not exist")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # max_pixels decides
            with Image.open(path) as im:
                w, h = im.size
                if w * h > max_pixels:
                    raise CapeInputError(f"{path}: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels}",
                                         "image")
                return torch.from_numpy(np.asarray(im.convert("RGB"), dtype=np.uint8).copy())
    except CapeInputError:
        raise
    except UnidentifiedImageError as exc:
        raise CapeInputError(f"{path}: not an image file Pillow can read", "image") from exc
    except (Image.DecompressionBombError, OSError, SyntaxError, ValueError) as exc:  # truncated or corrupt
        raise CapeInputError(f"{path}: not a readable image ({exc})", "image") from exc
