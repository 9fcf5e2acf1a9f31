"""A table of client mistakes: each is answered 4xx with a JSON error naming the field, never a 500.

The shared server's limits (conftest): body 1 MiB, image 256 KiB / 512x512 px, samples 256, iterations 10,
candidates 8, images 4; the tiny model has horizon 4 and action_dim 2.
"""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from PIL import Image

from tests.support.pngs import encode_png, to_b64

pytestmark = pytest.mark.integration

Case = tuple[str, Callable[[list[str]], dict[str, Any]], int, str]


def _gif() -> str:
    buf = io.BytesIO()
    Image.new("RGB", (8, 8)).save(buf, format="GIF")
    return to_b64(buf.getvalue())


def _noise_png(side: int) -> str:
    return to_b64(encode_png(np.random.default_rng(0).integers(0, 255, (side, side, 3), dtype=np.uint8)))


def plan(**fields: Any) -> Callable[[list[str]], dict[str, Any]]:
    """A /plan JSON body: a valid request with `fields` changed (None deletes a field)."""
    def build(b64: list[str]) -> dict[str, Any]:
        body = {"image": b64[0], "goal": b64[1], "samples": 16, "iterations": 2, "elites": 4, **fields}
        return {"path": "/v1/plan", "json": {k: v for k, v in body.items() if v is not None}}
    return build


def raw(path: str, text: str | bytes, ctype: str = "application/json") -> Callable[[list[str]], dict[str, Any]]:
    """A body sent verbatim ({IMG} becomes a valid image), e.g. with JSON NaN literals."""
    def build(b64: list[str]) -> dict[str, Any]:
        data = text.replace("{IMG}", b64[0]) if isinstance(text, str) else text
        return {"path": path, "content": data, "headers": {"content-type": ctype}}
    return build


def body(path: str, **fields: Any) -> Callable[[list[str]], dict[str, Any]]:
    def build(b64: list[str]) -> dict[str, Any]:
        resolved = {k: (v(b64) if callable(v) else v) for k, v in fields.items()}
        return {"path": path, "json": resolved}
    return build


def multipart(files: dict[str, int], path: str = "/v1/plan", **data: str) -> Callable[[list[str]], dict[str, Any]]:
    def build(b64: list[str]) -> dict[str, Any]:
        return {"path": path, "files": {k: (f"{k}.png", base64.b64decode(b64[i])) for k, i in files.items()},
                "data": {"samples": "16", "iterations": "2", "elites": "4", **data}}
    return build


def chunked_oversize(b64: list[str]) -> dict[str, Any]:
    """No Content-Length: the streamed byte count must trip the limit."""
    def gen():
        yield b'{"image": "'
        for _ in range(40):
            yield b"A" * 32768
        yield b'"}'
    return {"path": "/v1/plan", "content": gen(), "headers": {"content-type": "application/json"}}


IMG = lambda b64: b64[0]  # noqa: E731
ACTS = [[[1.0, 0.0], [1.0, 0.0]]]

CASES: list[tuple[str, Callable[[list[str]], dict[str, Any]], int, str]] = [
    ("plan-missing-goal", plan(goal=None), 422, "goal"),
    ("plan-unknown-field", plan(horizn=3), 422, "horizn"),
    ("plan-not-an-image", plan(image=base64.b64encode(b"hello, not a png").decode()), 422, "image"),
    ("plan-bad-base64", plan(goal="!!!not base64!!!"), 422, "goal"),
    ("plan-gif", plan(image=_gif()), 422, "image"),
    ("plan-too-many-pixels", plan(image=to_b64(encode_png(np.zeros((600, 600, 3), np.uint8)))), 413, "image"),
    ("plan-too-many-bytes", plan(goal=_noise_png(300)), 413, "goal"),
    ("plan-horizon-above-model", plan(horizon=5), 422, "horizon"),
    ("plan-horizon-not-int", plan(horizon="abc"), 422, "horizon"),
    ("plan-too-many-samples", plan(samples=10_000), 422, "samples"),
    ("plan-samples-float", plan(samples=3.5), 422, "samples"),
    ("plan-too-many-iterations", plan(iterations=1000), 422, "iterations"),
    ("plan-one-elite", plan(elites=1), 422, "elites"),
    ("plan-elites-above-samples", plan(elites=20), 422, "elites"),
    ("plan-steps-above-horizon", plan(horizon=2, steps=3), 422, "steps"),
    ("plan-negative-seed", plan(seed=-1), 422, "seed"),
    ("plan-unknown-space", plan(space="voxels"), 422, "space"),
    ("plan-warm-start-shape", plan(horizon=2, warm_start=[[0.0, 0.0, 0.0]] * 2), 422, "warm_start"),
    ("plan-warm-start-nan-literal", raw("/v1/plan", '{"image": "{IMG}", "goal": "{IMG}", '
                                        '"warm_start": [[NaN, 0], [0, 0]]}'), 422, "warm_start.0.0"),
    ("plan-bounds-infinity-literal", raw("/v1/plan", '{"image": "{IMG}", "goal": "{IMG}", '
                                         '"bounds": {"low": [0, 0], "high": [Infinity, 1]}}'), 422, "bounds.high.0"),
    ("plan-bounds-dim", plan(bounds={"low": [0.0], "high": [1.0]}), 422, "bounds.low"),
    ("plan-bounds-low-above-high", plan(bounds={"low": [1.0, 0.0], "high": [0.0, 1.0]}), 422, "bounds"),
    ("plan-bounds-unknown-key", plan(bounds={"low": [0, 0], "high": [1, 1], "mid": [0, 0]}), 422, "bounds.mid"),
    ("plan-malformed-json", raw("/v1/plan", '{"image": "abc", '), 400, "body"),
    ("plan-deeply-nested-json", raw("/v1/plan", "[" * 200_000), 400, "body"),
    ("plan-json-array", raw("/v1/plan", "[1, 2]"), 422, "body"),
    ("plan-empty-body", raw("/v1/plan", ""), 422, "body"),
    ("plan-text-plain", raw("/v1/plan", "hello", "text/plain"), 415, "Content-Type"),
    ("plan-body-too-large", raw("/v1/plan", b"{" + b" " * (1024 * 1024 + 10) + b"}"), 413, "body"),
    ("plan-body-too-large-chunked", chunked_oversize, 413, "body"),
    ("plan-multipart-missing-goal", multipart({"image": 0}), 422, "goal"),
    ("plan-multipart-bad-warm-start", multipart({"image": 0, "goal": 1}, warm_start="[[1, 2"), 422, "warm_start"),
    ("plan-multipart-unknown-field", multipart({"image": 0, "goal": 1}, temperature="3"), 422, "temperature"),
    ("plan-form-missing-goal", multipart({"image": 0}, "/v1/plan/form"), 422, "goal"),
    ("plan-form-json-body", raw("/v1/plan/form", '{"image": "{IMG}", "goal": "{IMG}"}'), 415, "Content-Type"),
    ("encode-too-many-images", body("/v1/encode", images=lambda b: [b[0]] * 5), 422, "images"),
    ("encode-no-images", body("/v1/encode", images=[]), 422, "images"),
    ("encode-one-corrupt", body("/v1/encode", images=lambda b: [b[0], "aGVsbG8="]), 422, "images.1"),
    ("predict-action-dim", body("/v1/predict", image=IMG, actions=[[[1.0, 2.0, 3.0]]]), 422, "actions"),
    ("predict-ragged", body("/v1/predict", image=IMG, actions=[[[1.0, 2.0]], [[1.0, 2.0], [3.0, 4.0]]]), 422,
     "actions"),
    ("predict-horizon-above-model", body("/v1/predict", image=IMG, actions=[[[0.0, 0.0]] * 5]), 422, "actions"),
    ("predict-too-many-sequences", body("/v1/predict", image=IMG, actions=[[[0.0, 0.0]]] * 300), 422, "actions"),
    ("predict-nan-literal", raw("/v1/predict", '{"image": "{IMG}", "actions": [[[NaN, 0]]]}'), 422,
     "actions.0.0.0"),
    ("predict-huge-number", body("/v1/predict", image=IMG, actions=[[[1e300, 0.0]]]), 422, "actions"),
    ("predict-malformed-json", raw("/v1/predict", '{"image": '), 400, "body"),
    ("predict-bad-goal", body("/v1/predict", image=IMG, actions=ACTS, goal="aGVsbG8="), 422, "goal"),
    ("retrieve-too-many-candidates", body("/v1/retrieve", image=IMG, actions=ACTS[0],
                                          candidates=lambda b: [b[0]] * 9, k=1), 422, "candidates"),
    ("retrieve-k-above-candidates", body("/v1/retrieve", image=IMG, actions=ACTS[0],
                                         candidates=lambda b: [b[0]] * 2, k=3), 422, "k"),
    ("retrieve-corrupt-candidate", body("/v1/retrieve", image=IMG, actions=ACTS[0],
                                        candidates=lambda b: [b[0], "!!"], k=1), 422, "candidates.1"),
    ("retrieve-actions-3d", body("/v1/retrieve", image=IMG, actions=ACTS, candidates=lambda b: [b[0]], k=1), 422,
     "actions"),
]


@pytest.mark.parametrize(("name", "build", "status", "field"), CASES, ids=[c[0] for c in CASES])
def test_bad_request_is_4xx_naming_the_field(server, b64, name, build, status, field):
    kwargs = build(b64)
    r = server.client.post(kwargs.pop("path"), **kwargs)
    assert r.status_code == status, r.text
    error = r.json()["error"]
    assert error["field"] == field or str(error["field"]).startswith(field + "."), error
    assert error["code"] and error["message"]
    assert "Traceback" not in r.text
    assert r.headers["x-request-id"] == error["request_id"]


def test_table_is_large_enough():
    assert len(CASES) >= 20


def test_server_still_serves_after_the_bad_requests(server, b64):
    errors_before = server.metric("cape_requests_total", status="500")  # the server is shared with other files
    for name, build, _, _ in CASES:  # replay them all, then a good request must still work
        kwargs = build(b64)
        assert server.client.post(kwargs.pop("path"), **kwargs).status_code < 500, name
    r = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "samples": 16, "iterations": 2,
                                             "elites": 4, "seed": 0})
    assert r.status_code == 200, r.text
    assert server.metric("cape_requests_total", status="500") == errors_before
    assert server.worker._arriving == 0  # every refused request stopped counting as on its way to the queue


def test_limit_messages_name_the_limit(server, b64):
    r = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "samples": 10_000})
    assert "max_samples=256" in r.json()["error"]["message"]
    r = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "horizon": 9})
    assert "max horizon 4" in r.json()["error"]["message"]
    assert json.loads(r.text)["error"]["field"] == "horizon"
