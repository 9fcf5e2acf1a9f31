"""The API key is checked before the body is read, on every route; JSON that does not parse (nested too deep
too) is 400 `malformed_json` on every route."""

from __future__ import annotations

import pytest

from tests.support.live import connect, raw_request, read_response

pytestmark = pytest.mark.integration

JSON_ROUTES = ["/v1/plan", "/v1/encode", "/v1/predict", "/v1/retrieve"]
POST_ROUTES = [*JSON_ROUTES, "/v1/plan/form"]
MALFORMED = b'{"image": '
NESTED = b"[" * 100_000 + b"]" * 100_000  # 200 kB, within the test server's 1 MiB body limit


@pytest.fixture(scope="module")
def locked(tiny_checkpoint):
    from tests.service.conftest import server_settings
    from tests.support.live import LiveServer

    live = LiveServer(server_settings(tiny_checkpoint, api_keys=["key-one"])).start()
    yield live
    live.stop()


@pytest.mark.parametrize("path", POST_ROUTES)
def test_malformed_body_without_key_is_401(locked, path):
    ctype = "multipart/form-data; boundary=x" if path.endswith("/form") else "application/json"
    r = locked.client.post(path, content=MALFORMED, headers={"content-type": ctype})
    assert r.status_code == 401, r.text
    assert r.json()["error"]["code"] == "unauthorized" and r.headers["www-authenticate"] == "Bearer"


@pytest.mark.parametrize("path", POST_ROUTES)
def test_the_key_is_checked_before_the_body_is_read(locked, path):
    s = connect(locked)
    s.sendall(raw_request(path, b"", content_length=100_000))  # the promised body never comes
    data, seconds = read_response(s, 5)
    s.close()
    assert seconds is not None and data.startswith(b"HTTP/1.1 401"), data[:100]


@pytest.mark.parametrize("path", JSON_ROUTES)
@pytest.mark.parametrize("body", [MALFORMED, NESTED], ids=["truncated", "nested"])
def test_malformed_json_is_400_malformed_json_on_every_route(locked, path, body):
    r = locked.client.post(path, content=body, headers={"content-type": "application/json",
                                                         "authorization": "Bearer key-one"})
    assert r.status_code == 400, r.text
    error = r.json()["error"]
    assert (error["code"], error["field"]) == ("malformed_json", "body"), error
    assert error["message"].startswith("malformed JSON body")


def test_nested_json_in_a_form_field_is_a_4xx(locked, pngs):
    r = locked.client.post("/v1/plan/form", files={"image": pngs[0], "goal": pngs[1]},
                           data={"warm_start": "[" * 100_000}, headers={"authorization": "Bearer key-one"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "warm_start", r.text
