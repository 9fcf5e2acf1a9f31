"""`CapeClient` (blocking) and `AsyncCapeClient` (asyncio): the same methods, the same results.

    client = CapeClient("http://127.0.0.1:8000")
    result = client.plan(frame, goal_frame, horizon=5, steps=1, seed=0)
    robot.send(result.actions[0])          # raw units, (A,)

    arm = CapeClient("http://127.0.0.1:8000", model="arm")   # a server of several models: `client.models()`

Images: numpy (H, W, 3) uint8, PIL images, paths or PNG/JPEG bytes (see `cape_client.images`).
Option names are the wire contract's (`horizon`, `samples`, `iterations`, `elites`, `steps`, `seed`,
`warm_start`, `bounds`, `cost`, `space`); left out, the server's defaults apply (see `info().defaults`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Mapping
from typing import Any, TypeVar

import httpx
import numpy as np

from cape_client import calls
from cape_client.calls import BoundsLike, Call, Images
from cape_client.errors import CapeClientError
from cape_client.images import ImageFormat, ImageLike
from cape_client.results import PlanResult, PredictResult, RetrievalResult
from cape_client.transport import DEFAULT_RETRY_FOR_S, RetryPolicy, result_bytes
from cape_client.wire import HealthResponse, InfoResponse, ModelEntry

T = TypeVar("T")
__version__ = "0.1.0"
DEFAULT_TIMEOUT = 30.0  # seconds per attempt; a paper-sized plan takes ~1-3 s on a 2-core CPU


class _Base:
    """Settings and request building shared by both clients."""

    def __init__(self, base_url: str, api_key: str | None = None, *, timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
                 retries: int | None = None, backoff: float = 0.25, max_backoff: float = 8.0,
                 retry_for: float = DEFAULT_RETRY_FOR_S,
                 image_format: ImageFormat = "png", jpeg_quality: int = 90,
                 headers: Mapping[str, str] | None = None, model: str | None = None, resize: bool = True) -> None:
        """`model`: the served model every call goes to (its name from `models()`); None: the server's default.
        `resize`: frames larger than the model's (`info().action_contract.frame_size`, read at the first call
        that sends images) are resized to it before they are encoded, so they cost the wire only what the model
        reads; False sends them as they are."""
        if image_format not in ("png", "jpeg"):
            raise ValueError(f"image_format must be 'png' or 'jpeg', got {image_format!r}")
        self.base_url = base_url.rstrip("/")
        self.retry = RetryPolicy(retries=retries, backoff=backoff, max_backoff=max_backoff, retry_for=retry_for)
        self.encoder = calls.Encoder(image_format, jpeg_quality)
        self._sized = not resize  # whether the encoder knows the frame size (or is told not to resize)
        self.model = calls.model_name(model)
        self._http_args: dict[str, Any] = {"base_url": self.base_url, "timeout": timeout,
                                           "headers": self._headers(api_key, headers)}

    @staticmethod
    def _headers(api_key: str | None, extra: Mapping[str, str] | None) -> dict[str, str]:
        headers = {"User-Agent": f"cape-client/{__version__}", "Accept": "application/json"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        return {**headers, **(extra or {})}

    def _size(self, info: InfoResponse) -> None:
        """The encoder resizes to the model's frame size from now on (none recorded: it sends frames as they are)."""
        contract = info.action_contract
        size = tuple(contract.frame_size) if contract is not None and contract.frame_size else None
        self.encoder = dataclasses.replace(self.encoder, size=size)  # type: ignore[arg-type]
        self._sized = True

    def _plan_call(self, image: ImageLike, goal: ImageLike, options: dict[str, Any]) -> Call[PlanResult]:
        return calls.plan(self.encoder, image, goal, {**options, "model": self.model})

    def __repr__(self) -> str:  # never the API key
        model = "" if self.model is None else f", model={self.model!r}"
        return f"{type(self).__name__}({self.base_url!r}{model})"


class CapeClient(_Base):
    """Blocking client over one httpx connection pool (keep-alive); use as a context manager or call close()."""

    def __init__(self, base_url: str, api_key: str | None = None, **kwargs: Any) -> None:
        super().__init__(base_url, api_key, **kwargs)
        self._http = httpx.Client(**self._http_args)

    def info(self) -> InfoResponse:
        """The model card: encoder, image size, action dim and names, max horizon, checkpoint sha256, defaults."""
        return self._run(calls.info(self.model))

    def models(self) -> list[ModelEntry]:
        """The server's models: name, `default` (the one calls without `model` get) and card (`.info`)."""
        return self._run(calls.models()).models

    def health(self) -> HealthResponse:
        return self._run(calls.health())

    def ready(self) -> bool:
        """One /readyz probe, no retries: True when the model is loaded and warmed."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout: float = 60.0, interval: float = 0.25) -> None:
        """Block until /readyz says ready; CapeClientError after `timeout` seconds."""
        end = time.monotonic() + timeout
        while not self.ready():
            if time.monotonic() > end:
                raise CapeClientError(f"{self.base_url} not ready after {timeout:.0f} s")
            time.sleep(interval)

    def encode(self, images: Images) -> np.ndarray:
        """Images -> (n, D) projected state tokens (unit vectors)."""
        if not self._sized:
            self._size(self.info())
        return self._run(calls.encode(self.encoder, images, self.model))

    def predict(self, image: ImageLike, actions: Any, goal: ImageLike | None = None) -> PredictResult:
        """actions (N, H, A) or one (H, A) sequence, raw units -> predictions (N, H, D) and, with a goal, costs (N,)."""
        if not self._sized:
            self._size(self.info())
        return self._run(calls.predict(self.encoder, image, actions, goal, self.model))

    def retrieve(self, image: ImageLike, actions: Any, candidates: Images, k: int = 5) -> RetrievalResult:
        """Rank `candidates` by how well they match the predicted outcome of `actions` (H, A) from `image`."""
        if not self._sized:
            self._size(self.info())
        return self._run(calls.retrieve(self.encoder, image, actions, candidates, k, self.model))

    def plan(self, image: ImageLike, goal: ImageLike, *, horizon: int | None = None, samples: int | None = None,
             iterations: int | None = None, elites: int | None = None, steps: int | None = None,
             seed: int | None = None, warm_start: Any = None, bounds: BoundsLike | None = None,
             cost: str | None = None, space: str | None = None, prefix: Any = None,
             planner: str | None = None) -> PlanResult:
        """CEM from `image` towards `goal`. `.actions` (steps, A) raw units; `.plan` (H, A); `.cost`, `.costs`.

        `prefix` (P, A): raw actions the robot will still execute from `image` before the plan starts (the rest
        of its current chunk); the plan continues from where they leave it, and starts after them. `planner`:
        "cem" or "inverse" (the model's inverse dynamics head; /v1/info `planners`), default the model's."""
        if not self._sized:
            self._size(self.info())
        return self._run(self._plan_call(image, goal, {
            "horizon": horizon, "samples": samples, "iterations": iterations, "elites": elites, "steps": steps,
            "seed": seed, "warm_start": warm_start, "bounds": bounds, "cost": cost,
            "space": space, "prefix": prefix, "planner": planner}))

    def _run(self, call: Call[T]) -> T:
        t0, attempt = time.perf_counter(), 0
        while True:
            outcome = self._send(call)
            delay = self.retry.delay(attempt, outcome, time.perf_counter() - t0)
            if delay is None:
                raw = result_bytes(outcome, f"{call.method} {self.base_url}{call.path}", attempt + 1)
                return call.parse(raw, 1000 * (time.perf_counter() - t0))
            time.sleep(delay)
            attempt += 1

    def _send(self, call: Call[Any]) -> httpx.Response | httpx.TransportError:
        try:
            return self._http.request(call.method, call.path, json=call.body)
        except httpx.TransportError as exc:
            return exc

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> CapeClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


class AsyncCapeClient(_Base):
    """asyncio client with CapeClient's methods as coroutines; `async with AsyncCapeClient(url) as client:`."""

    def __init__(self, base_url: str, api_key: str | None = None, **kwargs: Any) -> None:
        super().__init__(base_url, api_key, **kwargs)
        self._http = httpx.AsyncClient(**self._http_args)

    async def info(self) -> InfoResponse:
        return await self._run(calls.info(self.model))

    async def models(self) -> list[ModelEntry]:
        return (await self._run(calls.models())).models

    async def health(self) -> HealthResponse:
        return await self._run(calls.health())

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz")).status_code == 200
        except httpx.TransportError:
            return False

    async def wait_ready(self, timeout: float = 60.0, interval: float = 0.25) -> None:
        end = time.monotonic() + timeout
        while not await self.ready():
            if time.monotonic() > end:
                raise CapeClientError(f"{self.base_url} not ready after {timeout:.0f} s")
            await asyncio.sleep(interval)

    async def encode(self, images: Images) -> np.ndarray:
        if not self._sized:
            self._size(await self.info())
        return await self._run(calls.encode(self.encoder, images, self.model))

    async def predict(self, image: ImageLike, actions: Any, goal: ImageLike | None = None) -> PredictResult:
        if not self._sized:
            self._size(await self.info())
        return await self._run(calls.predict(self.encoder, image, actions, goal, self.model))

    async def retrieve(self, image: ImageLike, actions: Any, candidates: Images, k: int = 5) -> RetrievalResult:
        if not self._sized:
            self._size(await self.info())
        return await self._run(calls.retrieve(self.encoder, image, actions, candidates, k, self.model))

    async def plan(self, image: ImageLike, goal: ImageLike, *, horizon: int | None = None,
                   samples: int | None = None, iterations: int | None = None, elites: int | None = None,
                   steps: int | None = None, seed: int | None = None, warm_start: Any = None,
                   bounds: BoundsLike | None = None, cost: str | None = None,
                   space: str | None = None, prefix: Any = None, planner: str | None = None) -> PlanResult:
        if not self._sized:
            self._size(await self.info())
        return await self._run(self._plan_call(image, goal, {
            "horizon": horizon, "samples": samples, "iterations": iterations, "elites": elites, "steps": steps,
            "seed": seed, "warm_start": warm_start, "bounds": bounds, "cost": cost,
            "space": space, "prefix": prefix, "planner": planner}))

    async def _run(self, call: Call[T]) -> T:
        t0, attempt = time.perf_counter(), 0
        while True:
            outcome = await self._send(call)
            delay = self.retry.delay(attempt, outcome, time.perf_counter() - t0)
            if delay is None:
                raw = result_bytes(outcome, f"{call.method} {self.base_url}{call.path}", attempt + 1)
                return call.parse(raw, 1000 * (time.perf_counter() - t0))
            await asyncio.sleep(delay)
            attempt += 1

    async def _send(self, call: Call[Any]) -> httpx.Response | httpx.TransportError:
        try:
            return await self._http.request(call.method, call.path, json=call.body)
        except httpx.TransportError as exc:
            return exc

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncCapeClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()

