"""CapeClient against a real server on loopback: every call, every image form, typed results, errors."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from cape_client import CapeAPIError, CapeClient, CapeRequestError, InfoResponse, PlanResult, image_bytes
from PIL import Image

pytestmark = pytest.mark.integration


@pytest.fixture
def client(server) -> CapeClient:
    with CapeClient(server.url, retries=0, timeout=30) as c:
        yield c


def test_info_and_health(client: CapeClient) -> None:
    info = client.info()
    assert isinstance(info, InfoResponse)
    assert (info.action_dim, info.horizon, info.encoder) == (2, 4, "conv")
    assert len(info.checkpoint_sha256) == 64
    assert client.health().status == "ok"
    assert client.ready()


def test_plan_returns_typed_arrays_in_raw_units(client: CapeClient, frames: list[np.ndarray]) -> None:
    r = client.plan(frames[0], frames[2], horizon=3, samples=24, iterations=2, elites=4, steps=2, seed=7)
    assert isinstance(r, PlanResult)
    assert r.actions.shape == (2, 2) and r.actions.dtype == np.float32
    assert r.plan.shape == (3, 2)
    np.testing.assert_array_equal(r.actions, r.plan[:2])
    assert r.costs.shape == (2,) and np.isfinite(r.cost)
    assert {"plan", "total"} <= r.timing_ms.keys()
    assert r.seed == 7 and r.horizon == 3
    assert r.latency_ms >= r.timing_ms["total"] * 0.5 > 0  # measured by the client, around the server's total


def test_plan_options_reach_the_server(client: CapeClient, frames: list[np.ndarray]) -> None:
    """Same seed, same plan; bounds clip; warm_start changes the outcome; cost mode accepted."""
    a = client.plan(frames[0], frames[1], horizon=4, seed=3)
    b = client.plan(frames[0], frames[1], horizon=np.int64(4), seed=np.int64(3))  # numpy scalars are fine
    np.testing.assert_array_equal(a.plan, b.plan)
    bounded = client.plan(frames[0], frames[1], horizon=4, seed=3, bounds=([-0.1, -0.2], [0.1, 0.2]))
    assert np.all(np.abs(bounded.plan) <= np.array([0.1, 0.2]) + 1e-6)
    warm = client.plan(frames[0], frames[1], horizon=4, seed=3, warm_start=np.full((4, 2), 2.0), cost="all")
    assert not np.array_equal(warm.plan, a.plan)


def test_image_forms_are_equivalent(client: CapeClient, frames: list[np.ndarray], tmp_path: Path) -> None:
    """Array, PIL image, PNG path and PNG bytes are the same pixels, so the same seed gives the same plan."""
    path = tmp_path / "frame.png"
    Image.fromarray(frames[0]).save(path)
    forms = [frames[0], Image.fromarray(frames[0]), path, str(path), path.read_bytes()]
    plans = [client.plan(f, frames[3], horizon=2, seed=1).plan for f in forms]
    for p in plans[1:]:
        np.testing.assert_array_equal(p, plans[0])


def test_jpeg_client(server, frames: list[np.ndarray]) -> None:
    with CapeClient(server.url, image_format="jpeg") as c:
        assert c.plan(frames[0], frames[1], horizon=2, seed=0).actions.shape == (2, 2)
    assert image_bytes(frames[0], "jpeg").startswith(b"\xff\xd8\xff")


def test_encode(client: CapeClient, frames: list[np.ndarray]) -> None:
    emb = client.encode(frames[:3])
    assert emb.shape == (3, 16)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-4)
    assert client.encode(frames[0]).shape == (1, 16)  # one image
    np.testing.assert_allclose(client.encode(np.stack(frames[:3])), emb, atol=1e-6)  # an (n, H, W, 3) batch


def test_predict(client: CapeClient, frames: list[np.ndarray]) -> None:
    acts = np.random.default_rng(0).normal(size=(5, 3, 2)).astype(np.float32)
    r = client.predict(frames[0], acts, goal=frames[1])
    assert r.predictions.shape == (5, 3, 16) and r.costs is not None and r.costs.shape == (5,)
    np.testing.assert_allclose(r.costs, 1 - r.predictions[:, -1] @ client.encode(frames[1])[0], atol=1e-4)
    one = client.predict(frames[0], acts[0])  # one (H, A) sequence, no goal
    assert one.predictions.shape == (1, 3, 16) and one.costs is None
    np.testing.assert_allclose(one.predictions[0], r.predictions[0], atol=1e-5)


def test_retrieve(client: CapeClient, frames: list[np.ndarray]) -> None:
    r = client.retrieve(frames[0], np.zeros((2, 2)), frames, k=3)
    assert len(r) == 3 and set(r.indices) <= set(range(len(frames)))
    assert np.all(np.diff(r.scores) <= 0)  # best first


@pytest.mark.parametrize(("call", "status", "code", "field"), [
    (lambda c, f: c.predict(f[0], np.zeros((2, 3, 3))), 422, "invalid_shape", "actions"),
    (lambda c, f: c.plan(f[0], f[1], warm_start=np.zeros((4, 3))), 422, "invalid_shape", "warm_start"),
    (lambda c, f: c.plan(f[0], f[1], horizon=9), 422, "limit_exceeded", "horizon"),
    (lambda c, f: c.plan(f[0], f[1], samples=10_000), 422, "limit_exceeded", "samples"),
    # a corrupt file is refused by the SDK itself now (test_image_rules.py); an image above the server's limit is not
    (lambda c, f: c.plan(np.zeros((2049, 2048, 3), np.uint8), f[1]), 413, "image_too_large", "image"),
    (lambda c, f: c.retrieve(f[0], np.zeros((2, 2)), f[:2], k=3), 422, "invalid_request", "k"),
    (lambda c, f: c.plan(f[0], f[1], bounds=([1.0, 1.0], [0.0, 0.0])), 422, "invalid_request", "bounds"),
])
def test_server_errors_map_to_cape_api_error(client: CapeClient, frames, call, status, code, field) -> None:
    with pytest.raises(CapeAPIError) as info:
        call(client, frames)
    err = info.value
    assert (err.status, err.code, err.field) == (status, code, field)
    assert err.message and err.message in str(err) and err.request_id
    assert client.plan(frames[0], frames[1], horizon=1).actions.shape == (1, 2)  # still serving


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"warm_start": [[float("nan"), 0.0]]}, "warm_start.0.0"),
    ({"seed": -1}, "seed"),
    ({"elites": 1}, "elites"),
])
def test_local_checks_name_the_field(client: CapeClient, frames, kwargs, field) -> None:
    with pytest.raises(CapeRequestError) as info:
        client.plan(frames[0], frames[1], **kwargs)
    assert info.value.field == field


@pytest.mark.parametrize(("image", "message"), [
    (np.full((8, 8, 3), 2.0, np.float32), "dtype float32: its values span"),  # floats must be in [0, 1]
    (np.zeros((8, 8, 5), np.uint8), "shape"),
    (b"not an image", "not a readable image"),
    ("/no/such/file.png", "cannot read"),
    (3.5, "unsupported image type"),
])
def test_bad_images_are_refused_locally(client: CapeClient, frames, image, message) -> None:
    with pytest.raises(CapeRequestError, match=message) as info:
        client.plan(image, frames[1])
    assert info.value.field == "image"


def test_unknown_option_is_a_type_error(client: CapeClient, frames) -> None:
    with pytest.raises(TypeError):
        client.plan(frames[0], frames[1], horizn=3)  # type: ignore[call-arg]


def test_other_image_formats_are_converted(client: CapeClient, frames) -> None:
    buf = io.BytesIO()
    Image.fromarray(frames[0]).save(buf, format="BMP")
    ref = client.plan(frames[0], frames[1], horizon=2, seed=5).plan
    np.testing.assert_array_equal(client.plan(buf.getvalue(), frames[1], horizon=2, seed=5).plan, ref)


def test_api_keys(make_server, frames) -> None:
    live = make_server(api_keys=["k1", "k2"]).start()
    with CapeClient(live.url, api_key="wrong", retries=0) as c, pytest.raises(CapeAPIError) as info:
        c.plan(frames[0], frames[1], horizon=1)
    assert info.value.status == 401
    with CapeClient(live.url, retries=0) as c, pytest.raises(CapeAPIError) as info:
        c.info()
    assert info.value.status == 401
    with CapeClient(live.url, api_key="k2") as c:
        assert c.plan(frames[0], frames[1], horizon=1).actions.shape == (1, 2)
        assert "k2" not in repr(c)
