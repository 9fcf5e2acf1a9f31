"""cape.images: the one decoding rule (the shared table of tests/support/image_cases.py, through `cape plan`'s
read_frame), and the resizing and pixel budget the server decodes with."""

import struct
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from cape.errors import CapeInputError
from cape.images import (
    DecodeOptions,
    ImageError,
    ImageTooLargeError,
    PixelBudget,
    decode_array,
    decode_image,
    read_frame,
)
from tests.support.image_cases import ACCEPTED, REFUSED, check_pixels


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


@pytest.mark.parametrize("case", ACCEPTED, ids=lambda c: c.name)
def test_the_shared_table_accepted(tmp_path, case):
    (tmp_path / "frame").write_bytes(case.build())
    check_pixels(case, read_frame(tmp_path / "frame").numpy())


@pytest.mark.parametrize("case", REFUSED, ids=lambda c: c.name)
def test_the_shared_table_refused(tmp_path, case):
    (tmp_path / "frame").write_bytes(case.build())
    with pytest.raises(ImageTooLargeError if case.too_large else ImageError, match=rf"frame: .*{case.refusal}"):
        read_frame(tmp_path / "frame")


def test_a_sixteen_bit_png_is_scaled_not_clipped_to_white(tmp_path):
    """The bug of issue 12: convert("RGB") clips 16-bit values, so any bright-ish 16-bit frame became white."""
    Image.fromarray(np.full((8, 8), 40000, dtype=np.uint16)).save(tmp_path / "wide.png")
    assert read_frame(tmp_path / "wide.png").unique().tolist() == [40000 >> 8]


def _jpeg(side: int) -> bytes:
    import io

    buf = io.BytesIO()
    smooth = np.zeros((side, side, 3), np.uint8)
    smooth[:, side // 2 :] = (200, 40, 90)
    Image.fromarray(smooth).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def test_size_resizes_while_decoding_and_drafts_jpeg(monkeypatch):
    from PIL import JpegImagePlugin

    drafts = []
    real = JpegImagePlugin.JpegImageFile.draft
    monkeypatch.setattr(JpegImagePlugin.JpegImageFile, "draft",
                        lambda im, mode, size: drafts.append(size) or real(im, mode, size))
    frame = decode_image(_jpeg(512), "big.jpg", DecodeOptions(size=16))
    assert frame.shape == (16, 16, 3) and drafts == [(16, 16)]
    assert abs(int(frame[8, 2, 0]) - 0) < 12 and abs(int(frame[8, 13, 0]) - 200) < 12  # both halves kept
    assert decode_image(_jpeg(512), "big.jpg").shape == (512, 512, 3) and drafts == [(16, 16)]  # no size, no draft


def test_the_resize_is_the_training_resize(tmp_path):
    """Antialiased bilinear: within a grey level of training's resize_frames (torch), which the model saw."""
    from cape.train.frames import resize_frames

    pixels = np.random.default_rng(3).integers(0, 256, (160, 136, 3), dtype=np.uint8)  # > EARLY_RESIZE_MIN
    Image.fromarray(pixels).save(tmp_path / "f.png")
    ours = decode_image(tmp_path / "f.png", "f.png", DecodeOptions(size=16)).astype(int)
    theirs = resize_frames(torch.from_numpy(pixels)[None], 16)[0].numpy().astype(int)
    assert np.abs(ours - theirs).max() <= 2 and np.abs(ours - theirs).mean() < 0.6


def test_frames_up_to_early_resize_times_the_input_are_kept_as_stored(tmp_path):
    """The model resizes those itself, so a server plans on exactly the pixels in-process planning sees."""
    from cape.images import EARLY_RESIZE, EARLY_RESIZE_MIN

    side = max(EARLY_RESIZE * 16, EARLY_RESIZE_MIN)
    pixels = np.random.default_rng(4).integers(0, 256, (side, 96, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(tmp_path / "f.png")
    assert np.array_equal(decode_image(tmp_path / "f.png", "f.png", DecodeOptions(size=16)), pixels)


def test_a_pixel_budget_counts_every_image_of_a_request(tmp_path, pixels):
    Image.fromarray(pixels).save(tmp_path / "f.png")  # 20 x 12 = 240 pixels
    budget = PixelBudget(500)
    for _ in range(2):
        decode_image(tmp_path / "f.png", "f.png", budget=budget)
    with pytest.raises(ImageTooLargeError, match="240 pixels on top of the request's 480 exceeds the request limit "
                       "of 500") as err:
        decode_image(tmp_path / "f.png", "third", budget=budget)
    assert (err.value.limit, err.value.allowed, err.value.field) == ("request", 500, "third")


def test_formats_limit_what_is_accepted(tmp_path, pixels):
    Image.fromarray(pixels).save(tmp_path / "f.bmp")
    with pytest.raises(ImageError, match="BMP images are not accepted; send JPEG or PNG"):
        decode_image(tmp_path / "f.bmp", "f.bmp", DecodeOptions(formats=frozenset({"PNG", "JPEG"})))


def test_a_folder_is_not_an_image(tmp_path):
    with pytest.raises(CapeInputError, match="not a regular file"):
        read_frame(tmp_path)


def _png(array: np.ndarray) -> bytes:
    import io

    out = io.BytesIO()
    Image.fromarray(array).save(out, format="PNG")
    return out.getvalue()


@pytest.mark.parametrize("side", [20, 300])  # kept as stored, and resized while decoded (> 4 x 64 px)
def test_an_array_frame_follows_the_rule_of_its_png(side):
    frame = np.random.default_rng(1).integers(0, 256, (side, side + 8, 3), dtype=np.uint8)
    options = DecodeOptions(size=64)
    assert np.array_equal(decode_array(frame, "image", options), decode_image(_png(frame), "image", options))


@pytest.mark.parametrize("bad", [np.zeros((8, 8, 3), np.float32), np.zeros((8, 8), np.uint8),
                                 np.zeros((8, 8, 4), np.uint8), np.zeros((0, 8, 3), np.uint8), [[1, 2, 3]]])
def test_an_array_frame_that_is_not_hwc_uint8_rgb_is_refused(bad):
    with pytest.raises(ImageError, match="image"):
        decode_array(bad, "image")


def test_an_array_frame_counts_against_the_limits():
    frame = np.zeros((100, 100, 3), np.uint8)
    with pytest.raises(ImageTooLargeError):
        decode_array(frame, "image", DecodeOptions(max_pixels=9_999))
    budget = PixelBudget(15_000)
    decode_array(frame, "image", budget=budget)
    with pytest.raises(ImageTooLargeError):
        decode_array(frame, "goal", budget=budget)
