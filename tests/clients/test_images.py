"""Images as robot code holds them (cape_client.images): every accepted form encodes to the original pixels,
every other form is refused with its shape and dtype named.

The original is (5, 7, 3) uint8: height, width and channels all differ, so a swapped axis cannot pass.
"""

from __future__ import annotations

import io
import subprocess
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from cape_client import CapeRequestError, image_b64, image_bytes
from PIL import Image

RGB = np.random.default_rng(0).integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
GREY = RGB[:, :, 0]


class ArrayOnly:
    """Not numpy, not torch: only the `__array__` protocol (as a JAX or xarray array has)."""

    def __init__(self, array: np.ndarray) -> None:
        self.array = array

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        return self.array if dtype is None else self.array.astype(dtype)


def chw(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(x, 2, 0))


def unit(x: np.ndarray, dtype: Any = np.float32) -> np.ndarray:
    return (x / 255.0).astype(dtype)


ACCEPTED: dict[str, Callable[[np.ndarray], Any]] = {
    "uint8 HWC": lambda x: x,
    "uint8 HWC, not contiguous": np.asfortranarray,
    "uint8 CHW": chw,
    "float32 HWC [0, 1]": unit,
    "float32 CHW [0, 1] (a LeRobot item)": lambda x: chw(unit(x)),
    "float64 HWC [0, 1]": lambda x: unit(x, np.float64),
    "float16 CHW [0, 1]": lambda x: chw(unit(x, np.float16)),
    "uint8 (1, H, W, 3)": lambda x: x[None],
    "float32 (1, 3, H, W)": lambda x: chw(unit(x))[None],
    "RGBA uint8 HWC": lambda x: np.concatenate([x, np.full((*x.shape[:2], 1), 9, np.uint8)], axis=2),
    "RGBA float CHW": lambda x: np.concatenate([chw(unit(x)), np.zeros((1, *x.shape[:2]), np.float32)]),
    "torch uint8 HWC": lambda x: torch.from_numpy(x.copy()),
    "torch float32 CHW [0, 1]": lambda x: torch.from_numpy(x.copy()).permute(2, 0, 1).float() / 255,
    "torch float32 (1, 3, H, W)": lambda x: (torch.from_numpy(x.copy()).permute(2, 0, 1).float() / 255)[None],
    "torch float64 HWC [0, 1]": lambda x: torch.from_numpy(x.copy()).double() / 255,
    "an object with __array__": lambda x: ArrayOnly(chw(unit(x))),
    "PIL RGB": Image.fromarray,
    "PIL RGBA": lambda x: Image.fromarray(x).convert("RGBA"),
    "PNG bytes": image_bytes,
}

GREY_ACCEPTED: dict[str, Callable[[np.ndarray], Any]] = {
    "uint8 (H, W)": lambda g: g,
    "uint8 (H, W, 1)": lambda g: g[:, :, None],
    "float32 (1, H, W)": lambda g: unit(g)[None],
    "torch float32 (1, 1, H, W)": lambda g: torch.from_numpy(unit(g))[None, None],
}


def decoded(png: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(png)) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("RGB"))


@pytest.mark.parametrize("make", ACCEPTED.values(), ids=ACCEPTED.keys())
def test_accepted_forms_encode_the_original_pixels(make: Callable[[np.ndarray], Any]) -> None:
    np.testing.assert_array_equal(decoded(image_bytes(make(RGB))), RGB)


@pytest.mark.parametrize("make", GREY_ACCEPTED.values(), ids=GREY_ACCEPTED.keys())
def test_grey_forms_encode_grey_pixels(make: Callable[[np.ndarray], Any]) -> None:
    np.testing.assert_array_equal(decoded(image_bytes(make(GREY))), np.repeat(GREY[:, :, None], 3, axis=2))


def test_floats_are_rounded_not_truncated() -> None:
    image = np.full((4, 6, 3), 0.5 / 255 + 1e-6, np.float64)  # 0.5 + e levels: round -> 1, truncate -> 0
    image[0, 0] = 1.0 - 0.4 / 255  # 254.6 levels: round -> 255
    out = decoded(image_bytes(image))
    assert out[1, 1, 0] == 1 and out[0, 0, 0] == 255


def test_base64_of_a_tensor_is_the_base64_of_its_pixels() -> None:
    tensor = torch.from_numpy(RGB.copy()).permute(2, 0, 1).float() / 255
    assert image_b64(tensor) == image_b64(RGB)


def grad_tensor() -> torch.Tensor:
    return torch.zeros(3, 5, 7, requires_grad=True)


REFUSED: dict[str, tuple[Callable[[], Any], list[str]]] = {
    "NaN": (lambda: np.where(RGB.max() == RGB, np.nan, unit(RGB)), ["[5, 7, 3]", "float32", "NaN"]),
    "inf": (lambda: np.full((5, 7, 3), np.inf, np.float32), ["[5, 7, 3]", "infinite"]),
    "floats in 0..255": (lambda: RGB.astype(np.float32), ["[5, 7, 3]", f"span [0, {RGB.max()}]", "not [0, 1]"]),
    "negative floats": (lambda: unit(RGB) - 0.5, ["not [0, 1]", "divide by 255"]),
    "batch of two": (lambda: np.stack([RGB, RGB]), ["[2, 5, 7, 3]", "batch of 2"]),
    "torch batch of two": (lambda: torch.zeros(2, 3, 5, 7), ["[2, 3, 5, 7]", "batch of 2"]),
    "two channels": (lambda: RGB[:, :, :2], ["[5, 7, 2]", "neither its first nor its last axis"]),
    "five channels CHW": (lambda: np.zeros((5, 6, 7), np.uint8), ["[5, 6, 7]", "1/3/4 channels"]),
    "empty": (lambda: np.zeros((0, 7, 3), np.uint8), ["[0, 7, 3]", "empty"]),
    "one dimension": (RGB.ravel, ["[105]", "1 dimensions"]),
    "five dimensions": (lambda: RGB[None, None], ["[1, 1, 5, 7, 3]", "5 dimensions"]),
    "int64": (lambda: RGB.astype(np.int64), ["dtype int64", "neither uint8 nor float"]),
    "bool": (lambda: RGB > 128, ["dtype bool", "neither uint8 nor float"]),
    "torch int64": (lambda: torch.zeros(5, 7, 3, dtype=torch.int64), ["dtype int64"]),
    "torch requires grad": (grad_tensor, ["cannot read Tensor", "detach().cpu()"]),
    "torch bfloat16": (lambda: torch.zeros(3, 5, 7, dtype=torch.bfloat16), ["cannot read Tensor"]),
    "a number": (lambda: 3, ["unsupported image type int", "accepted:"]),
    "a list of lists": (RGB.tolist, ["unsupported image type list"]),
}


@pytest.mark.parametrize(("make", "fragments"), REFUSED.values(), ids=REFUSED.keys())
def test_other_forms_are_refused_with_what_was_got_and_what_is_accepted(make: Callable[[], Any],
                                                                         fragments: list[str]) -> None:
    with pytest.raises(CapeRequestError) as err:
        image_bytes(make(), field="goal")
    message = str(err.value)
    assert all(f in message for f in fragments), message
    assert err.value.field == "goal"
    assert "accepted:" in message and "float 0..1" in message


def test_the_image_module_never_imports_torch() -> None:
    code = ("import sys, numpy as np; from cape_client import image_bytes; "
            "image_bytes(np.zeros((3, 4, 5), np.float32)); assert 'torch' not in sys.modules, 'torch imported'")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert run.returncode == 0, run.stderr
