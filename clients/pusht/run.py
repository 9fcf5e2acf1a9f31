"""Play gym-pusht closed loop through a running CAPE server, with the `cape_client` SDK.

The protocol is `cape eval mpc`'s (cape/eval/mpc.py), reused rather than re-implemented: the same held-out
episodes and goals (`make_episodes`), the same episode loop and success test (`run_episode`), the same
receding-horizon schedule (horizon shrinking to the goal's 5 steps, m actions executed per plan), the same
bounds, per-step seeds and warm starts. Only the planner differs: it sits behind HTTP. With the same
checkpoint and seeds, the per-episode outcomes match `cape eval mpc`'s (tests/clients check it).

    cape serve --checkpoint runs/demo/model.safetensors &
    python -m clients.pusht.run --url http://127.0.0.1:8000 --episodes 10 --seed 1 --gif episode.gif

The simulator side imports `cape` (gym-pusht wrapper, episode generator); planning goes only through HTTP.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from cape_client import CapeClient, InfoResponse, PlanResult, image_bytes, shift_plan
from cape_client.mpc import Pad

from cape.data.pusht import MAX_MOVE
from cape.eval.episodes import GOAL_STEPS, STRIDE, GoalEpisode, make_episodes
from cape.eval.mpc import EpisodeResult, baselines, run_episode, save_gif
from cape.eval.policies import MPCOptions
from cape.plan.cem import COST_SPACES
from cape.sim.pusht import PushTSim


def plan_schedule(opts: MPCOptions, t: int) -> tuple[int, int]:
    """(horizon, steps) of the plan made at model step t: `MPCOptions.schedule`, as `CapeMPC` plans."""
    return opts.schedule(t)


def plan_seed(seed: int, episode: int, t: int) -> int:
    """`CapeMPC._seed`'s rule: one seed per (run seed, episode, step), so reruns give the same plans."""
    return int(np.random.SeedSequence([seed, episode, t]).generate_state(1)[0])


@dataclass
class Latency:
    """One plan's times in ms: client round trip, and the server's own total and CEM time."""

    client: float
    server: float
    plan: float


class RemoteMPC:
    """`cape.eval.mpc.CapeMPC` over HTTP: the `Policy` protocol `run_episode` plays."""

    def __init__(self, client: CapeClient, opts: MPCOptions, seed: int, pad: Pad, action_dim: int) -> None:
        self.client, self.opts, self.seed, self.pad = client, opts, seed, pad
        self.bounds = ([-MAX_MOVE] * action_dim, [MAX_MOVE] * action_dim)
        self.episode = -1

    def reset(self, ep: GoalEpisode) -> None:
        self.goal = image_bytes(ep.goal_frame)  # encoded once; the server caches its token by hash
        self.last: PlanResult | None = None
        self.executed = 0
        self.latencies: list[Latency] = []
        self.episode += 1

    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        horizon, steps = plan_schedule(self.opts, t)
        result = self.client.plan(frame, self.goal, horizon=horizon, steps=steps, samples=self.opts.samples,
                                  elites=self.opts.elites, iterations=self.opts.iterations, cost=self.opts.cost,
                                  space=self.opts.space, seed=plan_seed(self.seed, self.episode, t), bounds=self.bounds,
                                  warm_start=self._warm_start(horizon))
        self.last, self.executed = result, len(result.actions)
        self.latencies.append(Latency(result.latency_ms, result.timing_ms.get("total", 0.0),
                                      result.timing_ms.get("plan", 0.0)))
        return result.actions

    def cost(self) -> tuple[int, float]:
        return len(self.latencies), sum(x.client for x in self.latencies)

    def _warm_start(self, horizon: int) -> np.ndarray | None:
        if self.last is None or not self.opts.warm_start:
            return None
        return shift_plan(self.last.plan, self.executed, horizon, self.pad)


@dataclass
class Run:
    results: list[EpisodeResult] = field(default_factory=list)
    latencies: list[list[Latency]] = field(default_factory=list)

    def success_rate(self, mask: list[bool] | None = None) -> float:
        picked = [r.success for r, m in zip(self.results, mask or [True] * len(self.results), strict=True) if m]
        return 100.0 * float(np.mean(picked)) if picked else float("nan")

    def flat(self, key: str) -> np.ndarray:
        return np.asarray([getattr(x, key) for ep in self.latencies for x in ep], dtype=np.float64)

    def ms_per_step(self) -> float:
        steps = sum(r.steps for r in self.results)
        return float(self.flat("client").sum() / steps) if steps else 0.0


def play(client: CapeClient, sim: PushTSim, episodes: list[GoalEpisode], opts: MPCOptions, seed: int,
         max_steps: int, pad: Pad, gif: tuple[int, list[np.ndarray]] | None, action_dim: int) -> Run:
    policy, run = RemoteMPC(client, opts, seed, pad, action_dim), Run()
    for i, ep in enumerate(episodes):
        frames = gif[1] if gif is not None and gif[0] == i else None
        result = run_episode(sim, ep, policy, max_steps, frames)
        run.results.append(result)
        run.latencies.append(list(policy.latencies))
        print_episode(i, ep, result, policy.latencies)
    return run


def print_episode(i: int, ep: GoalEpisode, r: EpisodeResult, lat: list[Latency]) -> None:
    client = np.mean([x.client for x in lat]) if lat else 0.0
    server = np.mean([x.server for x in lat]) if lat else 0.0
    print(f"episode {i:3d}: {'success' if r.success else 'fail   '} steps {r.steps:2d} plans {r.plans:2d} "
          f"block-moving {'yes' if ep.block_moving else 'no '} | ms/plan client {client:7.1f} server {server:7.1f} "
          f"| ms/step {r.plan_ms / max(r.steps, 1):7.1f}", flush=True)


def print_summary(run: Run, episodes: list[GoalEpisode], base: dict[str, Any] | None) -> None:
    moving = [e.block_moving for e in episodes]
    client, server, cem = run.flat("client"), run.flat("server"), run.flat("plan")
    print(f"\nsuccess {run.success_rate():.1f} % of {len(episodes)} episodes; block-moving "
          f"{run.success_rate(moving):.1f} % (n={sum(moving)})")
    if client.size:
        print(f"latency per step (planning wait, client side): {run.ms_per_step():.1f} ms")
        print(f"latency per plan, ms: client p50 {np.median(client):.1f} p95 {np.percentile(client, 95):.1f}; "
              f"server total p50 {np.median(server):.1f}; CEM p50 {np.median(cem):.1f}; "
              f"HTTP + encoding overhead p50 {np.median(client - server):.1f}")
    for name, r in (base or {}).items():
        print(f"baseline {name.replace('_', ' ')}: {r.rate():.1f} %")


def report(run: Run, episodes: list[GoalEpisode], opts: MPCOptions, args: argparse.Namespace,
           info: InfoResponse) -> dict[str, Any]:
    return {
        "success_rate": run.success_rate(), "episodes": len(episodes),
        "block_moving_success_rate": run.success_rate([e.block_moving for e in episodes]),
        "ms_per_step": run.ms_per_step(), "options": asdict(opts),
        "protocol": {"seed": args.seed, "goal_steps": GOAL_STEPS, "stride": STRIDE, "max_steps": args.max_steps,
                     "image_size": args.image_size, "url": args.url, "checkpoint_sha256": info.checkpoint_sha256},
        "per_episode": [{"success": r.success, "steps": r.steps, "plans": r.plans, "block_moving": e.block_moving,
                         "latency_ms": [asdict(x) for x in lat]}
                        for r, e, lat in zip(run.results, episodes, run.latencies, strict=True)],
    }


def options(args: argparse.Namespace, info: InfoResponse) -> MPCOptions:
    horizon = args.horizon or min(MPCOptions().horizon, info.horizon)  # the demo default, within the model's
    return MPCOptions(horizon=horizon, execute=args.execute, shrink=args.shrink, cost=args.cost,
                      samples=args.samples, elites=args.elites, iterations=args.iterations,
                      warm_start=not args.no_warm_start, space=args.space)


def warm_pad(info: InfoResponse) -> Pad:
    """CapeMPC pads warm starts with the CEM prior's mean (0 normalised) = the action mean in raw units.
    A server that reports `action_mean` gives it exactly; otherwise raw zero (exact for zero-mean actions)."""
    mean = getattr(info, "action_mean", None)
    return np.asarray(mean, dtype=np.float32) if mean is not None else "zero"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    d = MPCOptions()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the CAPE server")
    p.add_argument("--api-key", default=None)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1, help="held-out episodes and planner seeds (as cape eval mpc)")
    p.add_argument("--max-steps", type=int, default=3 * GOAL_STEPS, help="budget in model steps")
    p.add_argument("--image-size", type=int, default=96, help="rendered frame side (the PushT data's: 96)")
    p.add_argument("--horizon", type=int, default=None, help=f"H (default {d.horizon}, within the model's)")
    p.add_argument("--execute", type=int, default=d.execute, help="m: actions executed per plan (at most H)")
    p.add_argument("--shrink", action=argparse.BooleanOptionalAction, default=d.shrink)
    p.add_argument("--cost", choices=["final", "all"], default=d.cost)
    p.add_argument("--space", choices=list(COST_SPACES), default=d.space,
                   help="cost space, sent with every plan (overrides the server default; as cape eval mpc)")
    p.add_argument("--samples", type=int, default=d.samples)
    p.add_argument("--elites", type=int, default=d.elites)
    p.add_argument("--iterations", type=int, default=d.iterations)
    p.add_argument("--no-warm-start", action="store_true")
    p.add_argument("--image-format", choices=["png", "jpeg"], default="png",
                   help="png is lossless: the same pixels as in-process planning")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per request")
    p.add_argument("--baselines", action="store_true", help="also run do-nothing / straight / replay locally")
    p.add_argument("--gif", type=Path, default=None, help="save one episode (current frame | goal)")
    p.add_argument("--gif-episode", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write per-episode results and latencies here")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    with CapeClient(args.url, args.api_key, timeout=args.timeout, image_format=args.image_format) as client:
        client.wait_ready(timeout=120)
        info = client.info()
        opts = options(args, info)
        print(f"server {args.url}: model {info.model or '?'} ({info.encoder}, sha256 {info.checkpoint_sha256[:12]}); "
              f"{opts.label()}, N={opts.samples} K={opts.elites} J={opts.iterations}", flush=True)
        sim = PushTSim(image_size=args.image_size, stride=STRIDE)
        episodes = make_episodes(sim, args.seed, args.episodes, args.image_size)
        gif: list[np.ndarray] = []
        run = play(client, sim, episodes, opts, args.seed, args.max_steps, warm_pad(info),
                   (args.gif_episode, gif) if args.gif else None, info.action_dim)
    base = baselines(sim, episodes, args.max_steps) if args.baselines else None
    print_summary(run, episodes, base)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report(run, episodes, opts, args, info), indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.gif and gif:
        print(f"wrote {save_gif(args.gif, gif)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
