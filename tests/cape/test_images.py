"""read_frame: real image files of several formats and modes, and the files it must refuse."""

import struct
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from cape.errors import CapeInputError
from cape.images import read_frame


@pytest.fixture
def pixels():
    return np.random.default_rng(0).integers(0, 256, (12, 20, 3), dtype=np.uint8)


def test_png_round_trip(tmp_path, pixels):
    Image.fromarray(pixels).save(tmp_path / "f.png")
    frame = read_frame(tmp_path / "f.png")
    assert frame.dtype == torch.uint8 and frame.shape == (12, 20, 3)
    assert np.array_equal(frame.numpy(), pixels)


def test_alpha_is_dropped_and_grey_fills_all_channels(tmp_path, pixels):
    rgba = np.dstack([pixels, np.full(pixels.shape[:2], 7, dtype=np.uint8)])
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "rgba.png")
    assert np.array_equal(read_frame(tmp_path / "rgba.png").numpy(), pixels)
    Image.fromarray(pixels[..., 0], mode="L").save(tmp_path / "grey.png")
    grey = read_frame(tmp_path / "grey.png").numpy()
    assert grey.shape == (12, 20, 3) and all(np.array_equal(grey[..., c], pixels[..., 0]) for c in range(3))


def test_palette_image(tmp_path, pixels):
    Image.fromarray(pixels).convert("P").save(tmp_path / "p.png")
    assert read_frame(tmp_path / "p.png").shape == (12, 20, 3)


def test_jpeg(tmp_path):
    smooth = np.zeros((16, 24, 3), dtype=np.uint8)
    smooth[..., 0] = np.linspace(0, 255, 24, dtype=np.uint8)  # JPEG keeps a gradient nearly intact
    smooth[..., 2] = 200
    Image.fromarray(smooth).save(tmp_path / "f.jpg", quality=95)
    frame = read_frame(tmp_path / "f.jpg").numpy().astype(int)
    assert frame.shape == (16, 24, 3) and np.abs(frame - smooth).max() < 16


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.png"):
        read_frame(tmp_path / "nope.png")


def test_not_an_image(tmp_path):
    (tmp_path / "notes.png").write_text("not pixels")
    with pytest.raises(CapeInputError, match=r"notes\.png: not an image"):
        read_frame(tmp_path / "notes.png")


def test_truncated_png(tmp_path, pixels):
    Image.fromarray(pixels).save(tmp_path / "f.png")
    raw = (tmp_path / "f.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CapeInputError, match=r"cut\.png: not a readable image"):
        read_frame(tmp_path / "cut.png")


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height RGB pixels but whose data is empty."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


def test_too_many_pixels_is_refused_before_decoding(tmp_path):
    # Decoding this file would fail ("not a readable image"): the size error proves the check comes first.
    (tmp_path / "huge.png").write_bytes(_png_header_only(8000, 8000))
    with pytest.raises(CapeInputError, match=r"huge\.png: 8000x8000 = 64000000 pixels exceeds the limit of 50000000"):
        read_frame(tmp_path / "huge.png")


def test_max_pixels_is_a_parameter(tmp_path, pixels):
    Image.fromarray(pixels).save(tmp_path / "f.png")
    with pytest.raises(CapeInputError, match=r"20x12 = 240 pixels exceeds the limit of 100"):
        read_frame(tmp_path / "f.png", max_pixels=100)


def test_an_animation_is_refused(tmp_path, pixels):
    frames = [Image.fromarray(pixels), Image.fromarray(255 - pixels)]
    frames[0].save(tmp_path / "anim.gif", save_all=True, append_images=frames[1:])
    with pytest.raises(CapeInputError, match=r"anim\.gif: 2 frames"):
        read_frame(tmp_path / "anim.gif")


def test_a_multi_picture_jpeg_is_read_as_its_first_picture(tmp_path, pixels):
    Image.fromarray(pixels).save(tmp_path / "phone.jpg", format="MPO", save_all=True,
                                 append_images=[Image.fromarray(255 - pixels)], quality=95)
    frame = read_frame(tmp_path / "phone.jpg").numpy().astype(int)
    assert frame.shape == (12, 20, 3)
    assert np.abs(frame - pixels).mean() < np.abs(frame - (255 - pixels)).mean()  # the first picture


@pytest.mark.parametrize(("mode", "values"), [("I;16", np.uint16), ("F", np.float32)])
def test_wide_or_float_pixels_are_refused(tmp_path, mode, values):
    Image.fromarray(np.full((8, 8), 1000, dtype=values)).save(tmp_path / "wide.tif")
    with pytest.raises(CapeInputError, match=r"wide\.tif: pixel mode .* save the frame as 8-bit RGB"):
        read_frame(tmp_path / "wide.tif")


def test_a_folder_is_not_an_image(tmp_path):
    with pytest.raises(CapeInputError, match="not a regular file"):
        read_frame(tmp_path)
