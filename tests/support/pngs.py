"""Test images as the wire carries them: arrays -> PNG bytes -> base64 strings (the server only decodes)."""

from __future__ import annotations

import base64
import io

import numpy as np
from PIL import Image


def encode_png(array: np.ndarray) -> bytes:
    """(h, w, 3) uint8 -> PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.asarray(array, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def to_b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")
