"""A REAL uvicorn server on loopback for tests, and settings isolated from the developer's environment.

The server runs in a thread of the test process on a socket bound to port 0 before it starts (no free-port
race), so a client can be pointed at a server that starts later: until uvicorn listens, connections are refused.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import uvicorn
from prometheus_client.parser import text_string_to_metric_families

from cape import CapeConfig, CapeModel, save_checkpoint
from cape.contract import ActionContract
from cape.dtype import DtypeRequest
from service import Settings, create_app
from service.connections import uvicorn_config


class IsolatedSettings(Settings):
    """Settings from init arguments only (no environment, no .env): CAPE_* variables cannot change a test."""

    # fp32 unless a test asks: the server's auto default would pick bf16 on AMX machines and fp32 elsewhere,
    # so the same test would check different numbers on different CPUs.
    dtype: DtypeRequest = "fp32"

    @classmethod
    def settings_customise_sources(cls, settings_cls: Any, init_settings: Any, *_: Any, **__: Any) -> tuple:
        return (init_settings,)


class LiveServer:
    """uvicorn serving `create_app(settings)` on 127.0.0.1 in a background thread."""

    def __init__(self, settings: Settings, loader: Callable[[Settings], CapeModel] | None = None) -> None:
        self.app = create_app(settings, loader=loader)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))  # bound, not listening: connections are refused until start()
        self.url = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        # The same config as `cape serve` (connection limits included); host and port come from the socket.
        config = uvicorn_config(self.app, settings, loop="asyncio", lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)
        # The client drops an idle connection well before the server closes it (keep_alive_s): reusing one the
        # server is closing that very moment is a reset that no request caused.
        expiry = min(2.0, settings.keep_alive_s / 2)
        self.client = httpx.Client(base_url=self.url, timeout=60, limits=httpx.Limits(keepalive_expiry=expiry))

    @property
    def worker(self) -> Any:
        return self.app.state.worker

    def start(self, wait_ready: bool = True, timeout: float = 60) -> LiveServer:
        self.thread.start()
        until(lambda: self.server.started, timeout, "uvicorn did not start")
        if wait_ready:
            until(lambda: self.client.get("/readyz").status_code == 200, timeout, "server never became ready")
        return self

    def stop(self) -> None:
        self.client.close()
        if self.thread.is_alive():
            self.server.should_exit = True
            self.thread.join(20)
        self.sock.close()

    def metric(self, name: str, **labels: str) -> float:
        """Sum of the samples called `name` whose labels include `labels`."""
        text = self.client.get("/metrics").text
        return sum(s.value for fam in text_string_to_metric_families(text) for s in fam.samples
                   if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()))


def until(check: Callable[[], bool], timeout: float, message: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if check():
                return
        except httpx.TransportError:
            pass
        time.sleep(0.02)
    raise AssertionError(message)


def tiny_checkpoint_at(path: Path, contract: ActionContract | None = None, **config: Any) -> Path:
    """A tiny random model at `path`; `config` overrides preset fields (e.g. another action_dim); `contract`:
    the action contract it records."""
    import dataclasses

    import torch

    torch.manual_seed(0)
    model = CapeModel(dataclasses.replace(CapeConfig.preset("tiny"), **config))
    model.set_action_contract(contract)
    return save_checkpoint(model, path)


def tiny_arm_checkpoint_at(path: Path) -> Path:
    """A tiny model with 4-D actions (Meta-World's dx, dy, dz, gripper) and Meta-World's action contract (96 px
    frames): served beside the 2-D one, a request routed to the wrong model fails on the action shapes."""
    import dataclasses

    from cape.envs.metaworld import SPECS

    contract = dataclasses.replace(SPECS["push-v3"].contract(), frame_size=(96, 96))
    return tiny_checkpoint_at(path, contract, action_dim=4, action_names=("dx", "dy", "dz", "gripper"))


def connect(live: LiveServer) -> socket.socket:
    """A raw TCP connection to `live`, for what an HTTP client will not do (trickle, hang up, stay silent)."""
    host, port = live.url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def read_until_closed(sock: socket.socket, timeout: float) -> tuple[bytes, float | None]:
    """Everything the server sends, and the seconds until it closed the connection (None: still open)."""
    t0, data = time.monotonic(), b""
    sock.settimeout(0.05)
    while time.monotonic() - t0 < timeout:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except ConnectionResetError:
            return data, time.monotonic() - t0
        if not chunk:
            return data, time.monotonic() - t0
        data += chunk
    return data, None


class WorkerHold:
    """Wraps the engine's method for `kind` (`Engine.<kind>_batch`): each batch waits while held, then sleeps
    `delay_s`, then runs.

    Lets a test fill the queue, or make each job cost a known time, without burning CPU on slow plans."""

    def __init__(self, live: LiveServer, kind: str = "plan", delay_s: float = 0.0) -> None:
        engine, method = live.worker.engine, f"{kind}_batch"
        self._run, self.delay_s, self.started = getattr(engine, method), delay_s, 0
        self._open = threading.Event()
        self._open.set()
        setattr(engine, method, self._runner)  # Engine.run looks the method up on the instance

    def _runner(self, jobs: list[Any]) -> list[Any]:
        self.started += len(jobs)
        self._open.wait(60)
        time.sleep(self.delay_s)
        return self._run(jobs)

    def hold(self) -> None:
        self._open.clear()

    def release(self) -> None:
        self._open.set()


def raw_request(path: str, body: bytes, content_length: int | None = None, headers: str = "") -> bytes:
    """An HTTP/1.1 POST as bytes; `content_length` may promise more than `body` holds (a body never sent)."""
    length = len(body) if content_length is None else content_length
    return (f"POST {path} HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\nContent-Length: {length}\r\n"
            f"{headers}\r\n").encode() + body


def read_response(sock: socket.socket, timeout: float) -> tuple[bytes, float | None]:
    """One whole answer (head and Content-Length body), and the seconds it took (None: none within timeout)."""
    t0, data = time.monotonic(), b""
    sock.settimeout(timeout)
    while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < _content_length(data):
        try:
            chunk = sock.recv(65536)
        except (TimeoutError, ConnectionResetError):
            return data, None
        if not chunk:
            return data, None
        data += chunk
    return data, time.monotonic() - t0


def _content_length(data: bytes) -> int:
    for line in data.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value)
    return 0
