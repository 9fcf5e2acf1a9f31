"""read_frame: real image files of several formats and modes, and the files it must refuse."""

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


@pytest.mark.parametrize("mode", ["RGBA", "L", "P"])
def test_other_modes_become_rgb(tmp_path, pixels, mode):
    Image.fromarray(pixels).convert(mode).save(tmp_path / "f.png")
    assert read_frame(tmp_path / "f.png").shape == (12, 20, 3)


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


def test_too_many_pixels_is_refused_before_decoding(tmp_path, pixels):
    Image.fromarray(pixels).save(tmp_path / "f.png")
    with pytest.raises(CapeInputError, match=r"20x12 = 240 pixels exceeds the limit of 100"):
        read_frame(tmp_path / "f.png", max_pixels=100)
