"""Closed-loop episodes through a CAPE server, for runners that have only this package and a simulator.

`cape eval mpc` plays held-out goal episodes in process; `cape eval episodes` exports them to a JSON file; a
runner (clients/pusht/run.py, clients/metaworld/run.py) replays that file through the HTTP API with the same
protocol: the receding-horizon schedule, the per-step planner seeds and the warm starts of `cape_client.mpc`.
What differs per simulator is a `World` (`cape_client.episode`): the goal frame of an episode, its start, and
one model step (the plan's action -> the simulator's command, held for the contract's hold steps) with the
success test. The episode loop is `cape_client.episode.play_episode`, the one `cape eval mpc` plays.

    args = parse_args(argv, "my runner", Path("episodes.json"))
    data = load_episodes(MyEpisodesFile, args.episodes_file, args.episodes)   # a pydantic model of the file
    run(args, data, lambda contract: MyWorld(contract))                       # goal_frame / start / step
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np
from pydantic import BaseModel, Field, ValidationError

from cape_client.client import CapeClient
from cape_client.episode import NO_DELAY, Delay, World, play_episode
from cape_client.errors import CapeClientError
from cape_client.gif import save_gif
from cape_client.images import image_bytes
from cape_client.mpc import (
    PLANNER_EXECUTE,
    Pad,
    PlanLatency,
    after_prefix,
    nan_to_none,
    plan_schedule,
    plan_seed,
    shift_plan,
    success_rate,
)
from cape_client.results import PlanResult
from cape_client.wire import COST_MODE_NAMES, COST_SPACE_NAMES, PLANNER_NAMES, InfoResponse

__all__ = ["Contract", "Delay", "EpisodeProtocol", "EpisodeRecord", "EpisodeResult", "Latency", "Options",
           "RemotePolicy", "contract_of", "load_episodes", "options", "parse_args", "play", "run", "run_episode",
           "save_gif"]


# --- the action contract, as the server reports it -----------------------------------------------------


@dataclass(frozen=True)
class Contract:
    hold_steps: int  # simulator steps each action is held
    low: tuple[float, ...]  # per-dimension bounds of an action (the plan's CEM bounds)
    high: tuple[float, ...]
    frame: int  # side of the frames the model was trained on
    units: str = ""

    def __post_init__(self) -> None:
        if self.hold_steps < 1 or self.frame < 8 or len(self.low) != len(self.high):
            raise ValueError(f"bad action contract {self}: hold_steps >= 1, frame >= 8, one low/high per dim")


def contract_of(info: InfoResponse, fallback: Contract | None = None) -> Contract:
    """The server's action contract; `fallback`'s facts for what it does not report (None: all required)."""
    c = info.action_contract
    if c is None and fallback is not None:
        return fallback
    if c is None or (fallback is None and None in (c.hold_steps, c.low, c.high, c.frame_size)):
        raise SystemExit("the server's model reports no full action contract (hold_steps, low, high, frame_size): "
                         "serve a checkpoint trained by a current `cape train`")
    if c.relative is False:
        raise SystemExit("this model plans absolute targets: send them to env.step as they are, not as moves")
    f = fallback
    return Contract(hold_steps=c.hold_steps or f.hold_steps, low=tuple(c.low or f.low), high=tuple(c.high or f.high),
                    frame=c.frame_size[0] if c.frame_size else f.frame, units=c.units or (f.units if f else ""))


# --- the episodes file (`cape eval episodes` writes it) -------------------------------------------------


class Planning(BaseModel):
    """The schedule `cape eval mpc` plays the file's environment with by default (cape's EnvSpec.planning):
    the runner's defaults too, so both play the same episodes alike. Unset: the server's."""

    horizon: int | None = Field(None, ge=1)
    execute: int | None = Field(None, ge=1)
    shrink: bool | None = None
    space: str | None = None


class EpisodeProtocol(BaseModel):
    seed: int
    goal_steps: int = Field(ge=1)
    max_steps: int = Field(ge=1)
    planning: Planning = Planning()  # files written before it was recorded: the server's defaults


class EpisodeRecord(BaseModel):
    index: int = Field(ge=0, description="position in cape eval mpc's run: part of the planner seed")
    block_moving: bool


class EpisodesFileLike(Protocol):
    protocol: EpisodeProtocol
    episodes: Sequence[EpisodeRecord]


F = TypeVar("F", bound=BaseModel)


def load_episodes(model: type[F], path: Path, count: int | None) -> F:
    """The file validated as `model`, cut to its first `count` episodes (None or 0: all); a missing or
    malformed file ends the runner with what is wrong and where."""
    try:
        data = model.model_validate_json(path.read_bytes())
    except OSError as exc:
        raise SystemExit(f"episodes file {path}: {exc.strerror or exc} (write one with `cape eval episodes`)") from exc
    except ValidationError as exc:
        raise SystemExit(f"episodes file {path} is not a {model.__name__}: {exc.error_count()} problems, first "
                         f"{_first_error(exc)} (write one with `cape eval episodes --env ...`)") from exc
    return data.model_copy(update={"episodes": data.episodes[:count]}) if count else data


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    return f"at {'.'.join(str(x) for x in err['loc']) or 'the top'}: {err['msg']}"


# --- the planner: CAPE over HTTP, cape eval mpc's receding horizon --------------------------------------


@dataclass(frozen=True)
class Options:
    """cape eval mpc's defaults (`MPCOptions`): plan H, execute m, replan; shrink H to the goal's steps.

    The CEM knobs left None take the server's defaults (its /v1/info, which reports cape's): `options` fills
    them in, so this torch-free runner never retypes them."""

    horizon: int | None = None
    execute: int = 5
    shrink: bool = True
    cost: str | None = None
    samples: int | None = None
    elites: int | None = None
    iterations: int | None = None
    warm_start: bool = True
    space: str | None = None
    planner: str | None = None  # None: the model's (/v1/info `default_planner`)

    def label(self) -> str:
        return (f"H={self.horizon} m={self.execute} shrink={'on' if self.shrink else 'off'} cost={self.cost} "
                f"space={self.space}")


@dataclass
class Latency:
    """One plan's times in ms: client round trip, and the server's own total and CEM time."""

    client: float
    server: float
    plan: float


class RemotePolicy:
    """The loop's `Policy` through a `CapeClient`: receding-horizon CEM on the server, plan from the frame, execute
    m moves, replan warm-started (what cape's `LocalPolicy` does in process)."""

    def __init__(self, client: CapeClient, opts: Options, contract: Contract, protocol: EpisodeProtocol,
                 pad: Pad, space_limit: int | None = None) -> None:
        self.client, self.opts, self.protocol, self.pad = client, opts, protocol, pad
        self.bounds = (list(contract.low), list(contract.high))
        # the steps the cost space predicts (/v1/info `space_horizons`): a prefix and the plan share them
        self.space_limit = space_limit

    def reset(self, ep: EpisodeRecord, goal: np.ndarray) -> None:
        self.goal, self.episode = image_bytes(goal), ep.index  # encoded once; the server caches its token
        self.last: PlanResult | None = None
        self.latencies: list[Latency] = []

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray:
        """(m, A) actions in the contract's units; after `prefix` (P, A), those that follow it (the plan starts
        at step t + P, within the space's horizon less P), as `cape eval mpc`'s LocalPolicy plans."""
        o, ahead = self.opts, 0 if prefix is None else len(prefix)
        horizon, steps = plan_schedule(o.horizon, o.execute, o.shrink, self.protocol.goal_steps, t + ahead)
        if prefix is not None:
            if self.space_limit is None:
                raise ValueError("RemotePolicy(space_limit=...) is needed to plan after a prefix")
            horizon, steps = after_prefix(horizon, steps, self.space_limit - ahead)
        result = self.client.plan(frame, self.goal, horizon=horizon, steps=steps, samples=o.samples,
                                  elites=o.elites, iterations=o.iterations, cost=o.cost, space=o.space,
                                  seed=plan_seed(self.protocol.seed, self.episode, t), bounds=self.bounds,
                                  warm_start=self._warm_start(horizon), prefix=prefix, planner=o.planner)
        self.last = result
        self.latencies.append(Latency(result.latency_ms, result.timing_ms.get("total", 0.0),
                                      result.timing_ms.get("plan", 0.0)))
        return result.actions

    def _warm_start(self, horizon: int) -> np.ndarray | None:
        if self.last is None or not self.opts.warm_start:
            return None
        return shift_plan(self.last.plan, len(self.last.actions), horizon, self.pad)


def warm_pad(info: InfoResponse) -> Pad:
    """cape eval mpc pads warm starts with the CEM prior's mean: the action mean in raw units (`action_mean`),
    or raw zero from a server that does not report it (exact for zero-mean actions)."""
    return np.asarray(info.action_mean, dtype=np.float32) if info.action_mean is not None else "zero"


# --- the episodes ----------------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    success: bool
    steps: int  # model steps executed (to success, or the budget)
    latencies: list[Latency] = field(default_factory=list)


def run_episode(world: World[Any], ep: EpisodeRecord, policy: RemotePolicy, max_steps: int,
                frames: list[np.ndarray] | None = None, delay: Delay = NO_DELAY) -> EpisodeResult:
    """`cape_client.episode.play_episode` (cape eval mpc's loop) with the plans' latencies: from the start until
    the goal is reached or `max_steps` model steps are spent, with plans that take `delay`'s model steps,
    blocking or overlapping (default: none, step-synchronous)."""
    played = play_episode(world, ep, policy, max_steps, delay=delay, frames=frames)
    return EpisodeResult(played.success, played.steps, list(policy.latencies))


def play(world: World[Any], policy: RemotePolicy, data: EpisodesFileLike, max_steps: int,
         gif: tuple[int, list[np.ndarray]] | None = None, delay: Delay = NO_DELAY) -> list[EpisodeResult]:
    results = []
    for i, ep in enumerate(data.episodes):
        frames = gif[1] if gif is not None and gif[0] == i else None
        results.append(run_episode(world, ep, policy, max_steps, frames, delay))
        print_episode(i, ep, results[-1])
    return results


# --- output ---------------------------------------------------------------------------------------------


def print_episode(i: int, ep: EpisodeRecord, r: EpisodeResult) -> None:
    client = np.mean([x.client for x in r.latencies]) if r.latencies else 0.0
    server = np.mean([x.server for x in r.latencies]) if r.latencies else 0.0
    print(f"episode {i:3d}: {'success' if r.success else 'fail   '} steps {r.steps:2d} plans {len(r.latencies):2d} "
          f"block-moving {'yes' if ep.block_moving else 'no '} | ms/plan client {client:7.1f} server {server:7.1f}",
          flush=True)


def print_summary(results: list[EpisodeResult], data: EpisodesFileLike) -> None:
    moving = [e.block_moving for e in data.episodes]
    client = np.asarray([x.client for r in results for x in r.latencies])
    server = np.asarray([x.server for r in results for x in r.latencies])
    successes = [r.success for r in results]
    print(f"\nsuccess {success_rate(successes):.1f} % of {len(results)} episodes; block-moving "
          f"{success_rate(successes, moving):.1f} % (n={sum(moving)})")
    if client.size:
        steps = sum(r.steps for r in results)
        print(f"latency per step (planning wait, client side): {client.sum() / max(steps, 1):.1f} ms")
        print(f"latency per plan, ms: client p50 {np.median(client):.1f} p95 {np.percentile(client, 95):.1f}; "
              f"server total p50 {np.median(server):.1f}; HTTP + encoding overhead p50 "
              f"{np.median(client - server):.1f}")


def report(results: list[EpisodeResult], data: EpisodesFileLike, opts: Options, contract: Contract,
           args: argparse.Namespace, info: InfoResponse) -> dict[str, Any]:
    moving, successes = [e.block_moving for e in data.episodes], [r.success for r in results]
    return {
        "success_rate": success_rate(successes), "episodes": len(results),
        "block_moving_success_rate": success_rate(successes, moving), "options": asdict(opts),
        "contract": asdict(contract), "protocol": {**data.protocol.model_dump(), "max_steps": args.max_steps,
                                                   "latency_steps": args.latency_steps, "overlap": args.overlap,
                                                   "episodes_file": str(args.episodes_file), "url": args.url,
                                                   "model": args.model,
                                                   "checkpoint_sha256": info.checkpoint_sha256},
        "per_episode": [{"success": r.success, "steps": r.steps, "plans": len(r.latencies),
                         "block_moving": e.block_moving, "latency_ms": [asdict(x) for x in r.latencies]}
                        for r, e in zip(results, data.episodes, strict=True)],
    }


def write_json(path: Path, data: dict[str, Any]) -> None:
    """`data` as JSON; a rate over an empty subset (NaN) is written as null, which JSON has."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(nan_to_none(data), indent=2, allow_nan=False) + "\n")
    print(f"wrote {path}")


# --- command line ---------------------------------------------------------------------------------------


def options(args: argparse.Namespace, info: InfoResponse, planning: Planning | None = None) -> Options:
    """The command line's knobs; for those it leaves out the episodes file's `planning` (cape eval mpc's
    defaults for its environment), then the server's (its horizon: within the model's)."""
    d, o, planning = info.defaults, Options(), planning or Planning()
    if d is None:
        raise SystemExit("the server's /v1/info sends no CEM defaults (an older server?): update the server")
    planner = args.planner or info.default_planner
    return Options(horizon=args.horizon or planning.horizon or d.horizon,
                   execute=_first(args.execute, PLANNER_EXECUTE.get(planner or ""), planning.execute, o.execute),
                   shrink=_first(args.shrink, planning.shrink, o.shrink),
                   cost=args.cost or info.default_cost, samples=args.samples or d.samples,
                   elites=args.elites or d.elites, iterations=args.iterations or d.iterations,
                   warm_start=not args.no_warm_start, space=args.space or planning.space or info.default_space,
                   planner=planner)


def _first(*values: Any) -> Any:
    """The first value that is set (False is set)."""
    return next(v for v in values if v is not None)


def parse_args(argv: list[str] | None, description: str, episodes_file: Path, model: str | None = None
               ) -> argparse.Namespace:
    d = Options()
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the CAPE server")
    p.add_argument("--api-key", default=None)
    p.add_argument("--model", default=model, help="the served model to plan with (GET /v1/models; default: "
                                                  f"{model or 'the server first'})")
    p.add_argument("--episodes-file", type=Path, default=episodes_file,
                   help="held-out episodes from `cape eval episodes` (default: the one beside this runner)")
    p.add_argument("--episodes", type=int, default=10, help="the first N episodes of the file (0: all)")
    p.add_argument("--max-steps", type=int, default=None, help="budget in model steps (default: the file's)")
    # unset: the episodes file's `planning` (cape eval mpc's defaults for its environment), else the server's
    p.add_argument("--horizon", type=int, default=None, help="H (default: the file's, else the server's)")
    p.add_argument("--execute", type=int, default=None,
                   help=f"m: actions executed per plan, at most H (default: the file's, else {d.execute})")
    p.add_argument("--planner", choices=PLANNER_NAMES, default=None,
                   help="cem or inverse (the model's inverse dynamics head; default: the server's for the model)")
    p.add_argument("--shrink", action=argparse.BooleanOptionalAction, default=None,
                   help=f"shrink H to the goal's steps (default: the file's, else {'on' if d.shrink else 'off'})")
    p.add_argument("--cost", choices=COST_MODE_NAMES, default=None, help="cost mode (default: the server's)")
    p.add_argument("--space", choices=COST_SPACE_NAMES, default=None,
                   help="cost space, sent with every plan (default: the file's, else the server's, as cape eval "
                        "mpc's)")
    p.add_argument("--samples", type=int, default=None, help="CEM N (default: the server's)")
    p.add_argument("--elites", type=int, default=None, help="CEM K (default: the server's)")
    p.add_argument("--iterations", type=int, default=None, help="CEM J (default: the server's)")
    p.add_argument("--no-warm-start", action="store_true")
    p.add_argument("--image-format", choices=["png", "jpeg"], default="png",
                   help="png is lossless: the same pixels as in-process planning")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per request")
    p.add_argument("--latency-steps", type=int, default=0, metavar="D",
                   help="plans take D model steps while the world runs on (cape eval mpc --latency-steps): the "
                        "robot holds still for them, or with --overlap keeps executing its chunk")
    p.add_argument("--overlap", action="store_true",
                   help="plan during the current chunk's last D actions, with them as the plan's prefix "
                        "(MPCController(overlap=True)); the next chunk starts where they leave the robot")
    p.add_argument("--gif", type=Path, default=None, help="save one episode (current frame | goal)")
    p.add_argument("--gif-episode", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write per-episode results and latencies here")
    return p.parse_args(argv)


def run(args: argparse.Namespace, data: EpisodesFileLike, make_world: Callable[[Contract], World[Any]],
        fallback: Contract | None = None) -> int:
    """Connect, read the server's defaults and contract, play every episode, print and write the results."""
    args.max_steps = args.max_steps or data.protocol.max_steps
    try:
        return _run(args, data, make_world, fallback)
    except CapeClientError as exc:  # an unknown --model, a server that is down or refuses a request
        raise SystemExit(f"{args.url}: {exc}") from exc


def _run(args: argparse.Namespace, data: EpisodesFileLike, make_world: Callable[[Contract], World[Any]],
         fallback: Contract | None) -> int:
    gif: list[np.ndarray] = []
    with CapeClient(args.url, args.api_key, timeout=args.timeout, image_format=args.image_format,
                    model=args.model) as client:
        client.wait_ready(timeout=120)
        info = client.info()
        opts, contract = options(args, info, data.protocol.planning), contract_of(info, fallback)
        print(f"server {args.url}: model {info.name or '?'} ({info.model or '?'}, sha256 "
              f"{info.checkpoint_sha256[:12]}); {opts.label()}, N={opts.samples} K={opts.elites} "
              f"J={opts.iterations}; each action held {contract.hold_steps} steps, within "
              f"{contract.low}..{contract.high} {contract.units}", flush=True)
        limit = (info.space_horizons or {}).get(opts.space or info.default_space, info.horizon)
        policy = RemotePolicy(client, opts, contract, data.protocol, warm_pad(info), limit)
        keep = (args.gif_episode, gif) if args.gif else None
        delay = Delay(PlanLatency(args.latency_steps, args.overlap), len(contract.low))
        results = play(make_world(contract), policy, data, args.max_steps, keep, delay)
    print_summary(results, data)
    if args.json is not None:
        write_json(args.json, report(results, data, opts, contract, args, info))
    if args.gif and gif:
        print(f"wrote {save_gif(args.gif, gif)}")
    return 0
