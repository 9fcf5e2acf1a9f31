"""Play gym-pusht closed loop through a running CAPE server, with only `cape_client` and gym-pusht.

    pip install ./clients/python gym-pusht            # nothing else: no torch, no cape
    python clients/pusht/run.py --url http://127.0.0.1:8000 --episodes 10 --gif episode.gif

The model plans RELATIVE pusher moves (px); gym-pusht's `env.step` takes an ABSOLUTE target in [0, 512]^2,
and each of the model's steps is 5 simulator steps. So one model step is (`hold` below):

    target = np.clip(obs["agent_pos"] + move, env.action_space.low, env.action_space.high)
    for _ in range(hold_steps):                      # 5 for PushT
        obs, _, _, _, info = env.step(target)

The facts come from the server (`client.info().action_contract`: hold_steps, low/high bounds, units,
relative); a server that reports none gets PushT's (5 steps, +-80 px, 96 px frames).

The episodes are `cape eval mpc --seed 1`'s held-out goals, exported by `cape eval episodes` into
episodes_seed1.json beside this file (`--episodes-file` for others). Everything else is `cape eval mpc`'s
protocol: its success test (`reached`), receding-horizon schedule and per-step planner seeds (`plan_schedule`,
`plan_seed` and `success_rate` from cape_client.mpc: the very functions cape eval mpc uses) and warm starts.
With the same checkpoint, the per-episode outcomes match `cape eval mpc`'s (tests/clients/test_pusht.py
checks it).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0 with gymnasium)
import gymnasium as gym
import numpy as np
from cape_client import CapeClient, InfoResponse, PlanResult, image_bytes, shift_plan
from cape_client.mpc import Pad, plan_schedule, plan_seed, success_rate
from cape_client.wire import COST_MODE_NAMES, COST_SPACE_NAMES
from PIL import Image
from pydantic import BaseModel, Field

EPISODES_FILE = Path(__file__).with_name("episodes_seed1.json")
State = list[float]  # gym-pusht's pose: agent x, y, block x, y, angle


# --- the action contract: what the plan's numbers mean to gym-pusht ----------------------------------


@dataclass(frozen=True)
class Contract:
    hold_steps: int  # simulator steps each action is held
    low: tuple[float, ...]  # per-dimension bounds of a move, px (the plan's CEM bounds)
    high: tuple[float, ...]
    frame: int  # side of the frames the model was trained on

    def __post_init__(self) -> None:
        if self.hold_steps < 1 or self.frame < 8 or len(self.low) != len(self.high):
            raise ValueError(f"bad action contract {self}: hold_steps >= 1, frame >= 8, one low/high per dim")


PUSHT = Contract(hold_steps=5, low=(-80.0, -80.0), high=(80.0, 80.0), frame=96)  # when the server reports none


def contract_of(info: InfoResponse) -> Contract:
    """The server's action contract, or PushT's facts for what it does not report."""
    c = info.action_contract
    if c is None:
        return PUSHT
    if c.relative is False:
        raise SystemExit("this model plans absolute targets: send them to env.step as they are, not as moves")
    return Contract(hold_steps=c.hold_steps or PUSHT.hold_steps, low=tuple(c.low or PUSHT.low),
                    high=tuple(c.high or PUSHT.high), frame=c.frame_size[0] if c.frame_size else PUSHT.frame)


# --- the episodes file (`cape eval episodes` writes it) -----------------------------------------------


class Success(BaseModel):
    position_px: float = Field(gt=0)
    angle_rad: float = Field(gt=0)


class EpisodeProtocol(BaseModel):
    seed: int
    goal_steps: int = Field(ge=1)
    max_steps: int = Field(ge=1)
    success: Success


class Episode(BaseModel):
    index: int = Field(ge=0, description="position in cape eval mpc's run: part of the planner seed")
    goal: State = Field(min_length=5, max_length=5, description="the goal pose (the success test's)")
    start_reset: State = Field(min_length=5, max_length=5, description="reset_to_state landing on the start")
    goal_reset: State = Field(min_length=5, max_length=5, description="reset_to_state landing on the goal")
    block_moving: bool


class EpisodesFile(BaseModel):
    format: Literal["cape.pusht-episodes/1"]  # what `cape eval episodes` writes
    protocol: EpisodeProtocol
    episodes: list[Episode] = Field(min_length=1)


def load_episodes(path: Path, count: int | None) -> EpisodesFile:
    data = EpisodesFile.model_validate_json(path.read_bytes())
    return data.model_copy(update={"episodes": data.episodes[:count]}) if count else data


# --- the simulator: gym-pusht's public API only --------------------------------------------------------


def make_env(frame: int) -> gym.Env:
    return gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array",
                    observation_width=frame, observation_height=frame)


def hold(env: gym.Env, obs: dict[str, Any], move: np.ndarray, hold_steps: int) -> tuple[dict[str, Any], dict]:
    """One model step: the plan's relative move -> gym-pusht's absolute target, clipped to the table, held."""
    target = np.clip(obs["agent_pos"] + move, env.action_space.low, env.action_space.high)
    for _ in range(hold_steps):
        obs, _, _, _, info = env.step(target)
    return obs, info


def reached(info: dict[str, Any], goal: State, success: Success) -> bool:
    """cape eval mpc's success test: |(agent xy, block xy) - goal's| < 20 px and block angle within pi/9."""
    pose = np.concatenate([info["pos_agent"], info["block_pose"][:2]])
    angle = abs((info["block_pose"][2] - goal[4] + np.pi) % (2 * np.pi) - np.pi)
    return bool(np.linalg.norm(pose - np.asarray(goal[:4])) < success.position_px and angle < success.angle_rad)


def goal_frame(env: gym.Env, ep: Episode) -> np.ndarray:
    obs, _ = env.reset(options={"reset_to_state": ep.goal_reset})
    return obs["pixels"]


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

    def label(self) -> str:
        return (f"H={self.horizon} m={self.execute} shrink={'on' if self.shrink else 'off'} cost={self.cost} "
                f"space={self.space}")


@dataclass
class Latency:
    """One plan's times in ms: client round trip, and the server's own total and CEM time."""

    client: float
    server: float
    plan: float


class RemoteMPC:
    """Receding-horizon CEM on the server: plan from the frame, execute m moves, replan warm-started."""

    def __init__(self, client: CapeClient, opts: Options, contract: Contract, protocol: EpisodeProtocol,
                 pad: Pad) -> None:
        self.client, self.opts, self.protocol, self.pad = client, opts, protocol, pad
        self.bounds = (list(contract.low), list(contract.high))

    def reset(self, goal: np.ndarray, episode: int) -> None:
        self.goal, self.episode = image_bytes(goal), episode  # encoded once; the server caches its token
        self.last: PlanResult | None = None
        self.latencies: list[Latency] = []

    def act(self, frame: np.ndarray, t: int) -> np.ndarray:
        """(m, 2) relative moves in px."""
        o = self.opts
        horizon, steps = plan_schedule(o.horizon, o.execute, o.shrink, self.protocol.goal_steps, t)
        warm = self._warm_start(horizon)
        result = self.client.plan(frame, self.goal, horizon=horizon, steps=steps, samples=o.samples,
                                  elites=o.elites, iterations=o.iterations, cost=o.cost, space=o.space,
                                  seed=plan_seed(self.protocol.seed, self.episode, t), bounds=self.bounds,
                                  warm_start=warm)
        self.last = result
        self.latencies.append(Latency(result.latency_ms, result.timing_ms.get("total", 0.0),
                                      result.timing_ms.get("plan", 0.0)))
        return result.actions

    def _warm_start(self, horizon: int) -> np.ndarray | None:
        if self.last is None or not self.opts.warm_start:
            return None
        return shift_plan(self.last.plan, len(self.last.actions), horizon, self.pad)


class Policy(Protocol):
    latencies: list[Latency]

    def reset(self, goal: np.ndarray, episode: int) -> None: ...

    def act(self, frame: np.ndarray, t: int) -> np.ndarray: ...


def warm_pad(info: InfoResponse) -> Pad:
    """cape eval mpc pads warm starts with the CEM prior's mean: the action mean in raw units (`action_mean`),
    or raw zero from a server that does not report it (exact for zero-mean actions)."""
    return np.asarray(info.action_mean, dtype=np.float32) if info.action_mean is not None else "zero"


# --- the episode loop -----------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    success: bool
    steps: int  # model steps executed (to success, or the budget)
    latencies: list[Latency] = field(default_factory=list)


def run_episode(env: gym.Env, ep: Episode, policy: Policy, contract: Contract, protocol: EpisodeProtocol,
                max_steps: int, frames: list[np.ndarray] | None = None) -> EpisodeResult:
    """Play from the start until the goal is reached or `max_steps` model steps are spent (cape eval mpc's)."""
    goal = goal_frame(env, ep)
    obs, info = env.reset(options={"reset_to_state": ep.start_reset})
    policy.reset(goal, ep.index)
    t, done = 0, reached(info, ep.goal, protocol.success)
    _record(frames, obs, goal)
    while not done and t < max_steps:
        for move in policy.act(obs["pixels"], t)[: max_steps - t]:
            obs, info = hold(env, obs, move, contract.hold_steps)
            t, done = t + 1, reached(info, ep.goal, protocol.success)
            _record(frames, obs, goal)
            if done:
                break
    return EpisodeResult(done, t, list(policy.latencies))


def _record(frames: list[np.ndarray] | None, obs: dict[str, Any], goal: np.ndarray) -> None:
    if frames is not None:
        frames.append(np.concatenate([obs["pixels"], goal], axis=1))


def play(env: gym.Env, policy: Policy, data: EpisodesFile, contract: Contract, max_steps: int,
         gif: tuple[int, list[np.ndarray]] | None = None) -> list[EpisodeResult]:
    results = []
    for i, ep in enumerate(data.episodes):
        frames = gif[1] if gif is not None and gif[0] == i else None
        results.append(run_episode(env, ep, policy, contract, data.protocol, max_steps, frames))
        print_episode(i, ep, results[-1])
    return results


# --- output ---------------------------------------------------------------------------------------------


def print_episode(i: int, ep: Episode, r: EpisodeResult) -> None:
    client = np.mean([x.client for x in r.latencies]) if r.latencies else 0.0
    server = np.mean([x.server for x in r.latencies]) if r.latencies else 0.0
    print(f"episode {i:3d}: {'success' if r.success else 'fail   '} steps {r.steps:2d} plans {len(r.latencies):2d} "
          f"block-moving {'yes' if ep.block_moving else 'no '} | ms/plan client {client:7.1f} server {server:7.1f}",
          flush=True)


def print_summary(results: list[EpisodeResult], data: EpisodesFile) -> None:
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


def report(results: list[EpisodeResult], data: EpisodesFile, opts: Options, contract: Contract,
           args: argparse.Namespace, info: InfoResponse) -> dict[str, Any]:
    moving, successes = [e.block_moving for e in data.episodes], [r.success for r in results]
    return {
        "success_rate": success_rate(successes), "episodes": len(results),
        "block_moving_success_rate": success_rate(successes, moving), "options": asdict(opts),
        "contract": asdict(contract), "protocol": {**data.protocol.model_dump(), "max_steps": args.max_steps,
                                                   "episodes_file": str(args.episodes_file), "url": args.url,
                                                   "checkpoint_sha256": info.checkpoint_sha256},
        "per_episode": [{"success": r.success, "steps": r.steps, "plans": len(r.latencies),
                         "block_moving": e.block_moving, "latency_ms": [asdict(x) for x in r.latencies]}
                        for r, e in zip(results, data.episodes, strict=True)],
    }


def save_gif(path: Path, frames: list[np.ndarray], scale: int = 2, ms: int = 300) -> Path:
    """Frames (current | goal) as an animated GIF, upscaled for viewing."""
    images = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=ms, loop=0)
    return path


# --- command line ---------------------------------------------------------------------------------------


def options(args: argparse.Namespace, info: InfoResponse) -> Options:
    """The command line's knobs; the server's defaults for those it leaves out (its horizon: within the model's)."""
    d = info.defaults
    if d is None:
        raise SystemExit("the server's /v1/info sends no CEM defaults (an older server?): update the server")
    return Options(horizon=args.horizon or d.horizon, execute=args.execute, shrink=args.shrink,
                   cost=args.cost or info.default_cost, samples=args.samples or d.samples,
                   elites=args.elites or d.elites, iterations=args.iterations or d.iterations,
                   warm_start=not args.no_warm_start, space=args.space or info.default_space)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    d = Options()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the CAPE server")
    p.add_argument("--api-key", default=None)
    p.add_argument("--episodes-file", type=Path, default=EPISODES_FILE,
                   help="held-out episodes from `cape eval episodes` (default: cape eval mpc --seed 1's)")
    p.add_argument("--episodes", type=int, default=10, help="the first N episodes of the file (0: all)")
    p.add_argument("--max-steps", type=int, default=None, help="budget in model steps (default: the file's, 15)")
    p.add_argument("--horizon", type=int, default=None, help="H (default: the server's, within the model's)")
    p.add_argument("--execute", type=int, default=d.execute, help="m: actions executed per plan (at most H)")
    p.add_argument("--shrink", action=argparse.BooleanOptionalAction, default=d.shrink)
    p.add_argument("--cost", choices=COST_MODE_NAMES, default=None, help="cost mode (default: the server's)")
    p.add_argument("--space", choices=COST_SPACE_NAMES, default=None,
                   help="cost space, sent with every plan (default: the server's, as cape eval mpc's)")
    p.add_argument("--samples", type=int, default=None, help="CEM N (default: the server's)")
    p.add_argument("--elites", type=int, default=None, help="CEM K (default: the server's)")
    p.add_argument("--iterations", type=int, default=None, help="CEM J (default: the server's)")
    p.add_argument("--no-warm-start", action="store_true")
    p.add_argument("--image-format", choices=["png", "jpeg"], default="png",
                   help="png is lossless: the same pixels as in-process planning")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per request")
    p.add_argument("--gif", type=Path, default=None, help="save one episode (current frame | goal)")
    p.add_argument("--gif-episode", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write per-episode results and latencies here")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    data = load_episodes(args.episodes_file, args.episodes)
    args.max_steps = args.max_steps or data.protocol.max_steps
    gif: list[np.ndarray] = []
    with CapeClient(args.url, args.api_key, timeout=args.timeout, image_format=args.image_format) as client:
        client.wait_ready(timeout=120)
        info = client.info()
        opts, contract = options(args, info), contract_of(info)
        print(f"server {args.url}: model {info.model or '?'} (sha256 {info.checkpoint_sha256[:12]}); {opts.label()}, "
              f"N={opts.samples} K={opts.elites} J={opts.iterations}; each move held {contract.hold_steps} steps, "
              f"within {contract.low}..{contract.high} px", flush=True)
        policy = RemoteMPC(client, opts, contract, data.protocol, warm_pad(info))
        results = play(make_env(contract.frame), policy, data, contract, args.max_steps,
                       (args.gif_episode, gif) if args.gif else None)
    print_summary(results, data)
    if args.json is not None:
        write_json(args.json, report(results, data, opts, contract, args, info))
    if args.gif and gif:
        print(f"wrote {save_gif(args.gif, gif)}")
    return 0


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(main())
