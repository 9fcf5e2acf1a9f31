"""One table of image files for the one decoding rule (cape/images.py), run against all three paths:
`cape plan`'s decoder (tests/cape/test_images.py), the server over loopback (tests/service/test_images.py) and
the SDK's `image_bytes` (tests/clients/test_image_rules.py).

Each file is built here with Pillow (two with a hand-written PNG header: a 48-bit PNG Pillow cannot write, and
none else). An accepted case names the upright 8-bit RGB pixels every path must plan on, and the pixels a wrong
rule would give (16-bit clipped to white, the unrotated photo, the second picture): the tests check the result
is the expected one and not the wrong one. A refused case names a regex that every path's message matches
(the server's own where it refuses the format before the rule is reached: it takes PNG and JPEG only).
"""

from __future__ import annotations

import functools
import io
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from PIL import Image

H, W = 24, 40  # not square, neither side the tiny model's 16: a swapped axis or a skipped resize shows


@dataclass(frozen=True)
class ImageCase:
    name: str
    build: Callable[[], bytes]  # the file's bytes
    expected: np.ndarray | None = None  # (h, w, 3) uint8 that every path must decode to; None = refused
    wrong: np.ndarray | None = None  # what a wrong rule would decode it to
    lossy: bool = False  # JPEG: expected within JPEG_TOLERANCE and nearer than `wrong`, not exactly
    refusal: str = ""  # regex every path's message matches
    server_refusal: str | None = None  # the server refuses with this (it accepts only PNG and JPEG files)
    too_large: bool = False  # refused for its pixel count: 413 on the server, 422 otherwise

    def __post_init__(self) -> None:
        if (self.expected is None) == (not self.refusal):
            raise ValueError(f"{self.name}: give either the expected pixels or a refusal")


JPEG_TOLERANCE = 12.0  # mean absolute difference of a quality-95 JPEG of a two-tone picture from its source


def _save(image: Image.Image | list[Image.Image], fmt: str, **options: object) -> bytes:
    buf = io.BytesIO()
    if isinstance(image, list):
        image[0].save(buf, format=fmt, save_all=True, append_images=image[1:], **options)
    else:
        image.save(buf, format=fmt, **options)
    return buf.getvalue()


def _rgb(grey: np.ndarray) -> np.ndarray:
    return np.repeat(grey[:, :, None], 3, axis=2)


def _two_tone() -> np.ndarray:
    """Left half white, right half dark blue: survives JPEG, and a rotation or a swap is plain to see."""
    out = np.zeros((H, W, 3), np.uint8)
    out[:, : W // 2] = 255
    out[:, W // 2 :] = (20, 30, 120)
    return out


_RNG = np.random.default_rng(12)
_PIXELS = _RNG.integers(0, 256, (H, W, 3), dtype=np.uint8)
_GREY = _PIXELS[:, :, 0]
_ALPHA = _RNG.integers(0, 256, (H, W), dtype=np.uint8)
_WIDE = (np.arange(H * W, dtype=np.uint32).reshape(H, W) * 65535 // (H * W - 1)).astype(np.uint16)  # 0..65535
_BITS = _PIXELS[:, :, 1] > 127
_PALETTE = Image.fromarray(_PIXELS).quantize(16)  # 16 colours: the expected pixels are the palette's
_TWO_TONE = _two_tone()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png48(rgb16: np.ndarray) -> bytes:
    """A 16-bit-per-channel RGB PNG (Pillow reads these but cannot write them)."""
    h, w, _ = rgb16.shape
    rows = b"".join(b"\x00" + rgb16[y].astype(">u2").tobytes() for y in range(h))
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib.compress(rows))
            + _png_chunk(b"IEND", b""))


def _exif_rotated() -> bytes:
    """A JPEG stored sideways with EXIF Orientation 6 (rotate 90° clockwise to view), as phones write them."""
    image = Image.fromarray(np.rot90(_TWO_TONE, 1))  # stored turned 90° counter-clockwise
    exif = image.getexif()
    exif[0x0112] = 6
    return _save(image, "JPEG", quality=95, exif=exif.tobytes())


@functools.cache
def _bomb() -> bytes:
    """A real 8000 x 8000 1-bit PNG of a few kB: 64 M pixels, above every path's limit (50 M at most)."""
    return _save(Image.new("1", (8000, 8000)), "PNG")


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


_48 = np.dstack([_WIDE, _WIDE[::-1], np.full((H, W), 40000, np.uint16)])

CASES: tuple[ImageCase, ...] = (
    ImageCase("RGB PNG", lambda: _save(Image.fromarray(_PIXELS), "PNG"), _PIXELS),
    ImageCase("16-bit grey PNG", lambda: _save(Image.fromarray(_WIDE), "PNG"), _rgb((_WIDE >> 8).astype(np.uint8)),
              wrong=_rgb(np.minimum(_WIDE, 255).astype(np.uint8))),  # convert("RGB") clips: nearly all white
    ImageCase("48-bit RGB PNG", lambda: _png48(_48), (_48 >> 8).astype(np.uint8),
              wrong=np.minimum(_48, 255).astype(np.uint8)),
    ImageCase("16-bit grey TIFF", lambda: _save(Image.fromarray(_WIDE), "TIFF"), _rgb((_WIDE >> 8).astype(np.uint8)),
              server_refusal="TIFF images are not accepted"),
    ImageCase("float TIFF (mode F)", lambda: _save(Image.fromarray(_WIDE.astype(np.float32)), "TIFF"),
              refusal="pixel mode F", server_refusal="TIFF images are not accepted"),
    ImageCase("32-bit integer TIFF (mode I)", lambda: _save(Image.fromarray(_WIDE.astype(np.int32)), "TIFF"),
              refusal="pixel mode I", server_refusal="TIFF images are not accepted"),
    ImageCase("palette PNG", lambda: _save(_PALETTE, "PNG"), np.asarray(_PALETTE.convert("RGB"))),
    ImageCase("grey PNG", lambda: _save(Image.fromarray(_GREY), "PNG"), _rgb(_GREY)),
    ImageCase("grey + alpha PNG", lambda: _save(Image.fromarray(np.dstack([_GREY, _ALPHA])), "PNG"), _rgb(_GREY)),
    ImageCase("RGBA PNG", lambda: _save(Image.fromarray(np.dstack([_PIXELS, _ALPHA])), "PNG"), _PIXELS),
    ImageCase("1-bit PNG", lambda: _save(Image.fromarray(_BITS), "PNG"), _rgb(_BITS.astype(np.uint8) * 255)),
    ImageCase("animated PNG", lambda: _save([Image.fromarray(_PIXELS), Image.fromarray(255 - _PIXELS)], "PNG"),
              refusal="2 frames \\(an animation"),
    ImageCase("animated GIF", lambda: _save([Image.fromarray(_PIXELS), Image.fromarray(255 - _PIXELS)], "GIF"),
              refusal="2 frames \\(an animation", server_refusal="GIF images are not accepted"),
    ImageCase("multi-picture JPEG (MPO)",
              lambda: _save([Image.fromarray(_TWO_TONE), Image.fromarray(255 - _TWO_TONE)], "MPO", quality=95),
              _TWO_TONE, wrong=255 - _TWO_TONE, lossy=True),
    ImageCase("EXIF-rotated JPEG", _exif_rotated, _TWO_TONE, wrong=np.rot90(_TWO_TONE, 1), lossy=True),
    ImageCase("CMYK JPEG", lambda: _save(Image.fromarray(_TWO_TONE).convert("CMYK"), "JPEG", quality=95),
              _TWO_TONE, wrong=255 - _TWO_TONE, lossy=True),
    ImageCase("truncated PNG", lambda: _truncated(_save(Image.fromarray(_PIXELS), "PNG")),
              refusal="not a readable image"),
    ImageCase("truncated JPEG", lambda: _truncated(_save(Image.fromarray(_TWO_TONE), "JPEG", quality=95)),
              refusal="not a readable image"),
    ImageCase("not an image", lambda: b"hello, not an image", refusal="not an image file Pillow can read",
              server_refusal="not an image file Pillow can read"),
    ImageCase("decompression bomb", _bomb, refusal="8000x8000 = 64000000 pixels exceeds the", too_large=True),
)
IDS = [c.name for c in CASES]
ACCEPTED = [c for c in CASES if c.expected is not None]
REFUSED = [c for c in CASES if c.expected is None]
SERVER_ACCEPTED = [c for c in ACCEPTED if c.server_refusal is None]
SERVER_REFUSED = [c for c in CASES if c.expected is None or c.server_refusal is not None]


def check_pixels(case: ImageCase, got: np.ndarray) -> None:
    """`got` (one path's decoding of the case) is the expected picture, and not the wrong one."""
    assert case.expected is not None
    assert got.dtype == np.uint8 and got.shape == case.expected.shape, (case.name, got.shape)
    if not case.lossy:
        np.testing.assert_array_equal(got, case.expected, err_msg=case.name)
        return
    off = np.abs(got.astype(float) - case.expected).mean()
    assert off < JPEG_TOLERANCE, f"{case.name}: mean difference {off:.1f} from the expected picture"
    if case.wrong is not None and case.wrong.shape == got.shape:
        assert off < np.abs(got.astype(float) - case.wrong).mean(), f"{case.name}: nearer the wrong picture"
