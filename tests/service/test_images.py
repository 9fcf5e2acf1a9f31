"""The server's images: the shared table of tests/support/image_cases.py over a live loopback server, frames
resized to the model's input as they are decoded, and max_request_pixels over all the images of a request.

A case's pixels cannot be read back from the server, so they are compared through /v1/encode: a lossless case
must embed exactly as a PNG of its expected pixels (the same pixels give the same embedding), a JPEG case
nearer to its expected pixels than to the wrong ones.
"""

from __future__ import annotations

import io
import re
import threading
import time

import numpy as np
import pytest
import torch
from cape_client.wire import EncodeRequest, PlanRequest, PredictRequest, RetrieveRequest
from PIL import Image

from cape import CapeConfig, load_checkpoint
from service import images
from service.jobs import EncodeJob, PlanJob, PredictJob, RetrieveJob
from tests.service.conftest import server_settings
from tests.support.image_cases import SERVER_ACCEPTED, SERVER_REFUSED, ImageCase
from tests.support.pngs import encode_png, to_b64

pytestmark = pytest.mark.integration


def _embed(server, images: list[bytes]) -> np.ndarray:
    r = server.client.post("/v1/encode", json={"images": [to_b64(i) for i in images]})
    assert r.status_code == 200, r.text
    return np.array(r.json()["embeddings"])


@pytest.mark.parametrize("case", SERVER_ACCEPTED, ids=lambda c: c.name)
def test_the_shared_table_accepted(server, case: ImageCase):
    assert case.expected is not None
    refs = [encode_png(case.expected)] + ([] if case.wrong is None else [encode_png(case.wrong)])
    got, expected, *wrong = _embed(server, [case.build(), *refs])
    if case.lossy:
        assert wrong and np.linalg.norm(got - expected) < np.linalg.norm(got - wrong[0])
    else:
        np.testing.assert_allclose(got, expected, atol=1e-6)
        assert not wrong or not np.allclose(got, wrong[0], atol=1e-4)  # e.g. a 16-bit frame is not white


@pytest.mark.parametrize("case", SERVER_REFUSED, ids=lambda c: c.name)
def test_the_shared_table_refused(server, case: ImageCase):
    r = server.client.post("/v1/encode", json={"images": [to_b64(case.build())]})
    error = r.json()["error"]
    assert (r.status_code, error["code"], error["field"]) == ((413, "image_too_large", "images.0") if case.too_large
                                                              else (422, "invalid_image", "images.0")), r.text
    assert re.search(case.server_refusal or case.refusal, error["message"]), error["message"]
    assert error["message"].startswith("images.0: ")


def test_a_sixteen_bit_frame_is_not_planned_as_white(server):
    """Issue 12: a 16-bit PNG embedded exactly as an all-white frame (its pixels clipped to 255)."""
    buf = io.BytesIO()
    Image.fromarray(np.full((32, 32), 30000, np.uint16)).save(buf, format="PNG")
    wide, white, grey = _embed(server, [buf.getvalue(), encode_png(np.full((32, 32, 3), 255, np.uint8)),
                                        encode_png(np.full((32, 32, 3), 30000 >> 8, np.uint8))])
    assert not np.allclose(wide, white, atol=1e-4)
    np.testing.assert_allclose(wide, grey, atol=1e-6)


def test_large_frames_are_resized_to_the_model_input_as_they_are_decoded(tiny_checkpoint):
    """Frames above EARLY_RESIZE x the input (16 px for the tiny model) are held at size x size, never the
    originals; the 96 px frames of the other tests stay as stored (the model resizes them, as in-process)."""
    from cape.images import EARLY_RESIZE, EARLY_RESIZE_MIN

    rng = np.random.default_rng(5)
    side = max(EARLY_RESIZE * 16, EARLY_RESIZE_MIN) + 8
    b64 = [to_b64(encode_png(rng.integers(0, 256, (side, 140, 3), dtype=np.uint8))) for _ in range(4)]
    cfg, s = CapeConfig.preset("tiny"), server_settings(tiny_checkpoint)
    acts = [[0.0, 0.0]] * 2
    jobs = [PlanJob.build(PlanRequest(image=b64[0], goal=b64[1]), cfg, s),
            EncodeJob.build(EncodeRequest(images=b64[:3]), cfg, s),
            PredictJob.build(PredictRequest(image=b64[0], actions=[acts], goal=b64[2]), cfg, s),
            RetrieveJob.build(RetrieveRequest(image=b64[0], actions=acts, candidates=b64[1:4], k=2), cfg, s)]
    frames = [jobs[0].image, jobs[0].goal, *jobs[1].frames, jobs[2].image, jobs[2].goal, jobs[3].image,
              *jobs[3].candidates]
    assert {f.array.shape for f in frames} == {(16, 16, 3)}


def test_resizing_early_changes_the_embedding_by_rounding_only(server, pusht_frames, pngs):
    """The model would resize a full frame the same way (antialiased bilinear), in float: the answers agree."""
    model = load_checkpoint(server.app.state.settings.checkpoint)
    with torch.no_grad():
        local = model.project(model.encode_state(model.context(torch.from_numpy(np.stack(pusht_frames[:2])))))
    np.testing.assert_allclose(_embed(server, pngs[:2]), local.numpy(), atol=2e-2)


def test_request_pixels_are_bounded_over_all_images(make_server, b64):
    """96 px frames: 9,216 pixels each. Three fit in 30,000 pixels, the fourth is refused naming the limit."""
    live = make_server(max_request_pixels=30_000)
    assert live.client.get("/v1/info").json()["limits"]["max_request_pixels"] == 30_000
    assert live.client.post("/v1/encode", json={"images": b64[:3]}).status_code == 200
    r = live.client.post("/v1/encode", json={"images": b64[:4]})
    assert r.status_code == 413, r.text
    assert r.json()["error"]["field"] == "images.3"
    assert "exceeds the server limit max_request_pixels=30000" in r.json()["error"]["message"]
    # /v1/retrieve counts its image and every candidate
    r = live.client.post("/v1/retrieve", json={"image": b64[0], "actions": [[0.0, 0.0]], "candidates": b64[1:4],
                                               "k": 1})
    assert (r.status_code, r.json()["error"]["field"]) == (413, "candidates.2"), r.text


def test_at_most_four_images_are_decoded_at_once(monkeypatch, pngs):
    """Requests decode in a pool of threads: the full-size images in memory at once are bounded too."""
    real, state, lock = images.decode_image, {"now": 0, "most": 0}, threading.Lock()

    def slow_decode(*args, **kwargs):
        with lock:
            state["now"] += 1
            state["most"] = max(state["most"], state["now"])
        time.sleep(0.05)
        with lock:
            state["now"] -= 1
        return real(*args, **kwargs)

    monkeypatch.setattr(images, "decode_image", slow_decode)
    lim = images.ImageLimits(1 << 20, 1 << 20, 16)
    threads = [threading.Thread(target=images.decode_bytes, args=(pngs[0], "image", lim)) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert state["most"] == 4
