"""Optional API keys: Bearer tokens on /v1, compared in constant time; health, readiness and metrics stay open."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.integration


@pytest.fixture
def locked(make_server):
    return make_server(api_keys=["key-one", "key-two"])


@pytest.mark.parametrize("header", [None, "Bearer wrong", "Bearer key-one-extra", "Basic key-one", "key-one",
                                    "Bearer"])
def test_missing_or_wrong_key_is_401(locked, header):
    headers = {"Authorization": header} if header is not None else {}
    r = locked.client.get("/v1/info", headers=headers)
    assert r.status_code == 401
    assert r.json()["error"]["field"] == "Authorization"
    assert r.headers["www-authenticate"] == "Bearer"


def test_every_configured_key_works_on_every_v1_route(locked, b64):
    for key in ("key-one", "key-two"):
        auth = {"Authorization": f"Bearer {key}"}
        assert locked.client.get("/v1/info", headers=auth).status_code == 200
        r = locked.client.post("/v1/encode", json={"images": [b64[0]]}, headers=auth)
        assert r.status_code == 200
    assert locked.client.post("/v1/encode", json={"images": [b64[0]]}).status_code == 401
    assert locked.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1]}).status_code == 401


def test_health_and_metrics_stay_open(locked):
    for path in ("/healthz", "/readyz", "/metrics"):
        assert locked.client.get(path).status_code == 200, path


def test_auth_off_by_default(server):
    assert server.client.get("/v1/info").status_code == 200
    assert server.client.get("/v1/info", headers={"Authorization": "Bearer anything"}).status_code == 200
