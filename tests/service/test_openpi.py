"""WS /v1/openpi with the real openpi-client 0.1.2: metadata, plans equal to /v1/plan's, keys, bad messages,
limits, and websocket robots batched together with HTTP ones on a real uvicorn server."""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import msgpack
import numpy as np
import pytest
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed, InvalidStatus

from tests.support.live import WorkerHold, until

pytestmark = pytest.mark.integration

CEM = {"samples": 32, "iterations": 2, "elites": 8, "horizon": 3}


def ws_url(live, query: str = "") -> str:
    return live.url.replace("http://", "ws://") + "/v1/openpi" + query


def _error(exc: RuntimeError) -> dict:
    """openpi-client raises a text frame as RuntimeError("Error in inference server:\\n<text>")."""
    return json.loads(str(exc).split("\n", 1)[1])["error"]


def test_metadata_is_the_model_card_and_a_plan_equals_the_http_plan(server, pusht_frames, pngs, b64):
    policy = WebsocketClientPolicy(host=ws_url(server))
    card = server.client.get("/v1/info").json()
    meta = policy.get_server_metadata()
    assert meta["action_dim"] == card["action_dim"] and meta["checkpoint_sha256"] == card["checkpoint_sha256"]
    http = server.client.post("/v1/plan", json={"image": b64[0], "goal": b64[5], "seed": 3, **CEM}).json()
    for image, goal in ((pusht_frames[0], pusht_frames[5]), (pngs[0], pngs[5])):  # arrays, and PNG bytes
        out = policy.infer({"image": image, "goal": goal, "seed": 3, **CEM})
        assert out["actions"].dtype == np.float32 and out["actions"].shape == (3, card["action_dim"])
        np.testing.assert_allclose(out["actions"], http["actions"], rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(out["plan"], http["plan"], rtol=1e-5, atol=1e-4)
        assert out["seed"] == 3 and out["timing_ms"]["total"] > 0


def test_prefix_and_numpy_knobs(server, pusht_frames):
    policy = WebsocketClientPolicy(host=ws_url(server))
    out = policy.infer({"image": pusht_frames[0], "goal": pusht_frames[4], "prefix": np.zeros((1, 2), np.float32),
                        "horizon": np.int64(2), "steps": 1, "samples": 32, "iterations": 2})
    assert out["actions"].shape == (1, 2) and out["plan"].shape == (2, 2) and out["horizon"] == 2


def test_keys_api_key_and_bearer(make_server, pusht_frames):
    locked = make_server(api_keys=["k-one"])
    policy = WebsocketClientPolicy(host=ws_url(locked), api_key="k-one")  # sends Authorization: Api-Key k-one
    assert policy.infer({"image": pusht_frames[0], "goal": pusht_frames[1], **CEM})["actions"].shape == (3, 2)
    with websockets.sync.client.connect(ws_url(locked), additional_headers={"Authorization": "Bearer k-one"}) as c:
        assert "action_dim" in msgpack_numpy.unpackb(c.recv())
    for key in (None, "wrong"):
        with pytest.raises(InvalidStatus) as info:
            WebsocketClientPolicy(host=ws_url(locked), api_key=key)
        assert info.value.response.status_code == 401
        assert json.loads(info.value.response.body)["error"]["field"] == "Authorization"
    assert locked.client.get("/v1/info", headers={"Authorization": "Api-Key k-one"}).status_code == 200


def _raw(conn, data: bytes | str) -> dict:
    conn.send(data)
    reply = conn.recv()
    assert isinstance(reply, str), "an error is a text frame"
    return json.loads(reply)["error"]


def _crafted(array: dict) -> bytes:
    return msgpack.packb({"image": array, "goal": array})


BAD_MESSAGES = [
    (b"\x00\xc1 not msgpack", 400, "malformed_message"),
    ("a text frame", 400, "malformed_message"),
    (msgpack.packb([1, 2, 3]), 400, "malformed_message"),
    (_crafted({b"__ndarray__": True, b"data": b"\0" * 10, b"dtype": "|u1", b"shape": [4, 4, 3]}), 400,
     "malformed_message"),  # data shorter than the shape
    (_crafted({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}), 400,
     "malformed_message"),  # object arrays would run code in numpy's unpickler
    (_crafted({b"__ndarray__": True, b"data": b"", b"dtype": "|u1", b"shape": [1, 1, 1, 1, 0]}), 400,
     "malformed_message"),
    (msgpack.packb({"image": list(range(5000))}), 400, "malformed_message"),  # containers bounded
    (msgpack.packb({"image": b"x"} | {f"k{i}": 0 for i in range(5000)}), 400, "malformed_message"),
]


@pytest.mark.parametrize(("data", "status", "code"), BAD_MESSAGES, ids=range(len(BAD_MESSAGES)))
def test_malformed_frames_get_error_frames_and_the_connection_serves_on(server, pusht_frames, data, status, code):
    policy = WebsocketClientPolicy(host=ws_url(server))
    assert _raw(policy._ws, data)["code"] == code
    assert policy.infer({"image": pusht_frames[0], "goal": pusht_frames[1], **CEM})["actions"].shape == (3, 2)


@pytest.mark.parametrize(("obs", "field"), [
    ({"goal": "frame"}, "image"),  # missing key
    ({"image": "f32", "goal": "frame"}, "image"),  # wrong dtype
    ({"image": "2d", "goal": "frame"}, "image"),  # wrong shape
    ({"image": "frame", "goal": "frame", "prompt": "push the T"}, "prompt"),  # not a plan field
    ({"image": "frame", "goal": "frame", "prefix": "nan"}, "prefix.0.0"),
    ({"image": "frame", "goal": "frame", "prefix": "wide"}, "prefix"),
    ({"image": "frame", "goal": b"not a png"}, "goal"),
    ({"image": "frame", "goal": "frame", "samples": 10**6}, "samples"),
])
def test_invalid_observations_name_the_field(server, pusht_frames, obs, field):
    values = {"frame": pusht_frames[0], "f32": pusht_frames[0].astype(np.float32), "2d": pusht_frames[0][..., 0],
              "nan": np.full((1, 2), np.nan), "wide": np.zeros((1, 3))}
    policy = WebsocketClientPolicy(host=ws_url(server))
    with pytest.raises(RuntimeError) as info:
        policy.infer({k: values.get(v, v) if isinstance(v, str) else v for k, v in obs.items()})
    error = _error(info.value)
    assert error["field"] == field, error
    assert error["code"] in ("invalid_request", "invalid_image", "invalid_shape", "limit_exceeded")


def _announce_frame(live, length: int) -> bytes:
    """A raw websocket that announces a binary frame of `length` bytes and sends none of them: what the server
    answers (it must refuse by the announced length, before any payload is read)."""
    import base64
    import os
    import socket
    import struct

    host, port = live.url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=30)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(f"GET /v1/openpi HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    data = b""
    while b"\r\n\r\n" not in data:
        data += sock.recv(65536)
    assert data.startswith(b"HTTP/1.1 101"), data[:80]
    sock.sendall(b"\x82\xff" + struct.pack(">Q", length) + b"\0\0\0\0" + b"\0" * 1024)  # masked, mask 0
    reply = data.split(b"\r\n\r\n", 1)[1]
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            break
        reply += chunk
    sock.close()
    return reply


def test_a_100_mb_message_is_refused_with_1009_and_the_server_serves_on(server, pusht_frames):
    reply = _announce_frame(server, 100 * 1024 * 1024)
    close = reply[reply.rfind(b"\x88"):]  # after the metadata frame: the close frame, code first
    assert close[:1] == b"\x88" and int.from_bytes(close[2:4], "big") == 1009, reply[-40:]
    policy = WebsocketClientPolicy(host=ws_url(server))
    with pytest.raises(ConnectionClosed):  # openpi-client sending it all: refused too (reset, or the 1009 close)
        policy.infer({"image": np.zeros((100 * 1024 * 1024,), np.uint8), "goal": pusht_frames[1]})
        policy._ws.recv()
    again = WebsocketClientPolicy(host=ws_url(server))
    assert again.infer({"image": pusht_frames[0], "goal": pusht_frames[1], **CEM})["actions"].shape == (3, 2)


def test_idle_connections_close_and_the_count_is_bounded(make_server, pusht_frames):
    # idle 3 s: long enough that neither connection idles out before the third is refused, even on a busy CPU
    live = make_server(websocket_idle_s=3.0, max_websockets=2, header_timeout_s=0.3)
    first = WebsocketClientPolicy(host=ws_url(live))
    second = WebsocketClientPolicy(host=ws_url(live))
    with pytest.raises(InvalidStatus) as info:
        WebsocketClientPolicy(host=ws_url(live))
    assert info.value.response.status_code == 503
    time.sleep(0.5)  # past the HTTP head deadline: a websocket is not an HTTP request in progress
    assert first.infer({"image": pusht_frames[0], "goal": pusht_frames[1], **CEM})["actions"].shape == (3, 2)
    with pytest.raises(ConnectionClosed) as closed:
        second._ws.recv(timeout=30)  # silent: closed after websocket_idle_s
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
    until(lambda: live.app.state.websockets < 2, 10, "the idle websocket was never let go")
    assert WebsocketClientPolicy(host=ws_url(live)).get_server_metadata()["action_dim"] == 2


def test_unknown_model_is_refused_at_the_handshake(server):
    with pytest.raises(InvalidStatus) as info:
        WebsocketClientPolicy(host=ws_url(server, "?model=nope"))
    assert info.value.response.status_code == 404


def test_16_websocket_and_16_http_robots_are_batched_together(make_server, pusht_frames, b64):
    live = make_server(max_batch=32, max_wait_ms=50, queue_size=64)
    policies = [WebsocketClientPolicy(host=ws_url(live)) for _ in range(16)]
    gate = WorkerHold(live)

    def ws_robot(i: int) -> dict:
        return policies[i].infer({"image": pusht_frames[i % 10], "goal": pusht_frames[9 - i % 10], "seed": i, **CEM})

    def http_robot(i: int) -> dict:
        with httpx.Client(base_url=live.url, timeout=60) as c:
            r = c.post("/v1/plan", json={"image": b64[i % 10], "goal": b64[9 - i % 10], "seed": i, **CEM})
            assert r.status_code == 200, r.text
            return r.json()

    gate.hold()  # the worker busy with a first plan while all 32 robots queue theirs
    with ThreadPoolExecutor(33) as pool:
        first = pool.submit(http_robot, 0)
        until(lambda: gate.started == 1, 30, "the first plan never started")
        ws_futures = [pool.submit(ws_robot, i) for i in range(16)]
        http_futures = [pool.submit(http_robot, i) for i in range(16)]
        until(lambda: len(live.worker._queue) == 32, 30, "the 32 plans never queued")
        gate.release()
        ws_answers, http_answers = [f.result() for f in ws_futures], [f.result() for f in http_futures]
        first.result()
    for ws, http in zip(ws_answers, http_answers, strict=True):  # same frames and seed: the same plan
        np.testing.assert_allclose(ws["actions"], http["actions"], rtol=1e-5, atol=1e-4)
    assert {a["batch_size"] for a in ws_answers + http_answers} == {32}  # one lockstep batch of both kinds
    metrics = live.client.get("/metrics").text
    assert 'cape_requests_total{endpoint="/v1/openpi",method="WS",model="default",status="200"} 16.0' in metrics
    assert "cape_websockets 16.0" in metrics


def test_a_prefix_outside_the_models_action_range_is_a_422_frame_as_over_http(tmp_path, pusht_frames, b64):
    from cape.contract import ActionContract
    from tests.service.conftest import server_settings
    from tests.support.live import LiveServer, tiny_checkpoint_at

    contract = ActionContract(units="px", relative=True, hold_steps=5, fps=2.0, low=(-10.0, -10.0),
                              high=(10.0, 10.0))
    live = LiveServer(server_settings(tiny_checkpoint_at(tmp_path / "c.safetensors", contract))).start()
    try:  # no `bounds` in the request: the planner checks the prefix against the model's recorded range
        http = live.client.post("/v1/plan", json={"image": b64[0], "goal": b64[1], "prefix": [[1e3, 0.0]], **CEM})
        assert http.status_code == 422 and http.json()["error"]["field"] == "prefix", http.text
        with pytest.raises(RuntimeError) as info:
            WebsocketClientPolicy(host=ws_url(live)).infer({"image": pusht_frames[0], "goal": pusht_frames[1],
                                                            "prefix": np.array([[1e3, 0.0]]), **CEM})
        error = _error(info.value)
        assert (error["code"], error["field"]) == (http.json()["error"]["code"], "prefix"), error
    finally:
        live.stop()
