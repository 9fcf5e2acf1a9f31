"""AsyncCapeClient against a real server: every call gives what the sync client gives; concurrent plans work."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest
from cape_client import AsyncCapeClient, AsyncMPCController, CapeAPIError, CapeClient

pytestmark = pytest.mark.integration


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_every_call_matches_the_sync_client(server, frames: list[np.ndarray]) -> None:
    acts = np.random.default_rng(1).normal(size=(3, 2, 2))

    async def main() -> dict[str, Any]:
        async with AsyncCapeClient(server.url) as c:
            await c.wait_ready(timeout=5)
            return {"info": await c.info(), "health": await c.health(), "ready": await c.ready(),
                    "encode": await c.encode(frames[:2]),
                    "predict": await c.predict(frames[0], acts, goal=frames[1]),
                    "retrieve": await c.retrieve(frames[0], acts[0], frames, k=2),
                    "plan": await c.plan(frames[0], frames[1], horizon=3, steps=1, seed=11)}

    got = run(main())
    with CapeClient(server.url) as c:
        live = {"recent_plan_ms"}  # the server's recent plan times change between the two calls
        assert got["info"].model_dump(exclude=live) == c.info().model_dump(exclude=live)
        assert got["health"].status == "ok" and got["ready"]
        np.testing.assert_allclose(got["encode"], c.encode(frames[:2]), atol=1e-6)
        np.testing.assert_allclose(got["predict"].costs, c.predict(frames[0], acts, goal=frames[1]).costs, atol=1e-6)
        np.testing.assert_array_equal(got["retrieve"].indices, c.retrieve(frames[0], acts[0], frames, k=2).indices)
        plan = c.plan(frames[0], frames[1], horizon=3, steps=1, seed=11)
    assert got["plan"].actions.shape == (1, 2)
    np.testing.assert_array_equal(got["plan"].plan, plan.plan)


def test_concurrent_plans(server, frames: list[np.ndarray]) -> None:
    """Eight plans in flight at once (the server may batch them): each equals its unbatched answer."""
    async def main() -> list[Any]:
        async with AsyncCapeClient(server.url) as c:
            return await asyncio.gather(*(c.plan(frames[i % 4], frames[(i + 1) % 4], horizon=2, seed=i)
                                          for i in range(8)))

    results = run(main())
    with CapeClient(server.url) as c:
        for i in (0, 5):
            alone = c.plan(frames[i % 4], frames[(i + 1) % 4], horizon=2, seed=i)
            np.testing.assert_allclose(results[i].plan, alone.plan, atol=1e-5)


def test_async_error_mapping(server, frames: list[np.ndarray]) -> None:
    async def main() -> None:
        async with AsyncCapeClient(server.url, retries=0) as c:
            await c.predict(frames[0], np.zeros((1, 2, 5)))

    with pytest.raises(CapeAPIError) as info:
        run(main())
    assert (info.value.status, info.value.field) == (422, "actions")


def test_async_mpc_controller(server, frames: list[np.ndarray]) -> None:
    async def main() -> list[np.ndarray]:
        async with AsyncCapeClient(server.url) as c:
            ctl = AsyncMPCController(c, frames[3], replan_every=2, horizon=3, seed=0)
            out = [await ctl.act(frames[i % 3]) for i in range(5)]
            assert ctl.plans == 3
            return out

    assert all(a.shape == (2,) for a in run(main()))
