"""CAPE_THREADS: auto by default (a thread count chosen per CEM iteration), parsed with a clear error, applied
by the worker thread and reported in /v1/info."""

from __future__ import annotations

import base64

import pytest
import torch
from pydantic import ValidationError

from cape import threads
from service.settings import Settings
from tests.support.pngs import encode_png


@pytest.fixture
def env(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    monkeypatch.delenv("CAPE_THREADS", raising=False)
    return monkeypatch


def test_auto_is_the_default(env):
    assert Settings().threads == threads.AUTO == threads.DEFAULT_THREADS


@pytest.mark.parametrize(("value", "parsed"), [("auto", "auto"), (" AUTO ", "auto"), ("1", 1), ("4", 4)])
def test_cape_threads_from_the_environment(env, value, parsed):
    env.setenv("CAPE_THREADS", value)
    assert Settings().threads == parsed


@pytest.mark.parametrize("value", ["0", "-1", "two"])
def test_a_bad_cape_threads_is_a_clear_error(env, value):
    env.setenv("CAPE_THREADS", value)
    with pytest.raises(ValidationError, match=rf"CAPE_THREADS='{value}': use 'auto' or a thread count >= 1"):
        Settings()


def test_a_fixed_count_is_reported(server):
    assert server.client.get("/v1/info").json()["threads"] == "1"  # the test servers pin one thread


def test_auto_plans_under_the_controller_and_says_so(make_server, pusht_frames):
    previous = torch.get_num_threads()
    try:
        live = make_server(threads="auto")
        frame = base64.b64encode(encode_png(pusht_frames[0])).decode()
        goal = base64.b64encode(encode_png(pusht_frames[3])).decode()
        r = live.client.post("/v1/plan", json={"image": frame, "goal": goal, "seed": 0})
        assert r.status_code == 200, r.text
        controller = threads.active()
        assert controller is not None and controller._mean  # the worker's plan iterations were timed
        info = live.client.get("/v1/info").json()
        assert info["threads"] == f"auto (now {controller.current})"
    finally:
        threads.install(None)
        torch.set_num_threads(previous)
