"""The SDK's copy of the one decoding rule: the shared table of tests/support/image_cases.py through
`image_bytes`, from bytes and from a file.

What the SDK sends is what the server will decode, so the bytes it returns are decoded here by cape.images
(the server's rule) and must give the case's expected pixels; a case the rules refuse must be refused before
anything is sent, with the same message.
"""

from __future__ import annotations

import io

import pytest
from cape_client import CapeRequestError, image_bytes
from cape_client import images as sdk_images
from PIL import Image

from cape import images as cape_images
from tests.support.image_cases import ACCEPTED, REFUSED, ImageCase, check_pixels


def _file(case: ImageCase, tmp_path) -> str:
    path = tmp_path / "frame"
    path.write_bytes(case.build())
    return str(path)


SOURCES = {"bytes": lambda case, tmp_path: case.build(), "file": _file}


@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("case", ACCEPTED, ids=lambda c: c.name)
def test_the_shared_table_accepted(case: ImageCase, source: str, tmp_path):
    sent = image_bytes(SOURCES[source](case, tmp_path))
    with Image.open(io.BytesIO(sent)) as im:
        assert im.format in ("PNG", "JPEG", "MPO")  # what the wire contract carries
    check_pixels(case, cape_images.decode_image(sent, "sent"))


@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("case", REFUSED, ids=lambda c: c.name)
def test_the_shared_table_refused(case: ImageCase, source: str, tmp_path):
    with pytest.raises(CapeRequestError, match=case.refusal) as err:
        image_bytes(SOURCES[source](case, tmp_path), field="goal")
    assert err.value.field == "goal"


def test_plain_png_and_jpeg_go_unchanged_and_sixteen_bit_is_converted():
    by_name = {c.name: c for c in ACCEPTED}
    for name in ("RGB PNG", "EXIF-rotated JPEG", "multi-picture JPEG (MPO)", "palette PNG"):
        data = by_name[name].build()
        assert image_bytes(data) == data, name  # no re-encoding: the server applies the same rules
    data = by_name["16-bit grey PNG"].build()
    with Image.open(io.BytesIO(image_bytes(data))) as im:
        assert (im.format, im.mode) == ("PNG", "RGB")  # 8-bit: even a server without the rule reads it right


def test_a_float_pil_image_is_refused_as_a_float_file_is():
    with pytest.raises(CapeRequestError, match="pixel mode F"):
        image_bytes(Image.new("F", (4, 4), 0.5))


def test_the_copy_keeps_the_rules_constants():
    assert sdk_images.MAX_PIXELS == cape_images.MAX_PIXELS
    assert sdk_images._EIGHT_BIT == cape_images.EIGHT_BIT and sdk_images._SIXTEEN_BIT == cape_images.SIXTEEN_BIT
