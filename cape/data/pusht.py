"""Generate PushT trajectories with the real gym-pusht simulator and a noisy scripted policy.

The policy strings together segments — pushes from varied contact points (with lateral offsets that
turn the block), goal-directed pushes, holds and random walks — so the block moves and turns, and
successive segments switch contact. Actions are relative pusher moves in workspace px (DESIGN.md §4).
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cape.data.format import DatasetMeta, write_dataset
from cape.progress import progress_bar
from cape.sim.pusht import ACTION_NAMES, ACTION_UNITS, GENERATOR, STATE_NAMES, PushTSim, PushTState

MAX_MOVE = 80.0  # px per model step; the PD controller covers ~96 % of it in 5 sim steps
SEGMENTS = ("push", "goal_push", "rotate", "hold", "random_walk")
SEGMENT_P = (0.4, 0.2, 0.15, 0.1, 0.15)


@dataclass(frozen=True)
class GeneratorConfig:
    episodes: int = 1000
    steps: int = 40  # model steps (actions) per episode
    stride: int = 5  # simulator steps per model step (DINO-WM: 5)
    image_size: int = 96
    seed: int = 0
    workers: int = 2

    def __post_init__(self) -> None:
        for name in ("episodes", "steps", "stride", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1")
        if not 16 <= self.image_size <= 512:
            raise ValueError(f"image_size={self.image_size}: must be in [16, 512]")


@dataclass(frozen=True)
class Trajectory:
    frames: np.ndarray  # (T + 1, S, S, 3) uint8
    actions: np.ndarray  # (T, 2) float32
    states: np.ndarray  # (T + 1, 5) float32: agent xy, block xy, block angle


Step = Callable[[PushTState], np.ndarray]


class ScriptedPushPolicy:
    """Noisy scripted pusher: samples a segment, then emits its relative moves one model step at a time."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.queue: deque[Step] = deque()

    def act(self, state: PushTState) -> np.ndarray:
        if not self.queue:
            self._plan_segment(state)
        move = self.queue.popleft()(state) + self.rng.normal(0.0, 3.0, 2)
        return np.clip(move, -MAX_MOVE, MAX_MOVE).astype(np.float32)

    def _plan_segment(self, state: PushTState) -> None:
        kind = SEGMENTS[self.rng.choice(len(SEGMENTS), p=SEGMENT_P)]
        rng = self.rng
        if kind == "hold":
            self.queue.extend([lambda s: np.zeros(2)] * int(rng.integers(1, 4)))
        elif kind == "random_walk":
            self.queue.extend([lambda s: rng.uniform(-60, 60, 2)] * int(rng.integers(2, 6)))
        else:
            direction, offset = self._push_geometry(kind, state)
            self._queue_push(direction, offset)

    def _push_geometry(self, kind: str, state: PushTState) -> tuple[np.ndarray, float]:
        """Push direction (unit) and lateral contact offset in px; larger offsets turn the block."""
        rng = self.rng
        if kind == "goal_push":
            goal = rng.uniform(100, 412, 2)
            delta = goal - state.block
            direction = delta / max(np.linalg.norm(delta), 1e-6)
        else:
            phi = rng.uniform(-np.pi, np.pi)
            direction = np.array([np.cos(phi), np.sin(phi)])
        offset = rng.uniform(25, 55) * rng.choice([-1, 1]) if kind == "rotate" else rng.uniform(-30, 30)
        return direction, offset

    def _queue_push(self, direction: np.ndarray, offset: float) -> None:
        rng = self.rng
        perp = np.array([-direction[1], direction[0]])
        standoff = rng.uniform(70, 100)

        def approach(s: PushTState) -> np.ndarray:
            return _toward(s.agent, s.block - standoff * direction + offset * perp, MAX_MOVE)

        speed = rng.uniform(15, 50)
        self.queue.extend([approach] * 3)
        self.queue.extend([lambda s: speed * direction] * int(rng.integers(2, 7)))


def clipped_move(agent: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(2,) relative pusher move from `agent` towards `target`, each dimension clipped to MAX_MOVE."""
    return np.clip(target - agent, -MAX_MOVE, MAX_MOVE)


def _toward(src: np.ndarray, dst: np.ndarray, limit: float) -> np.ndarray:
    delta = np.clip(dst, 15, 497) - src
    dist = np.linalg.norm(delta)
    return delta if dist <= limit else delta * (limit / dist)


def rollout(sim: PushTSim, start: PushTState, actions: Iterator[np.ndarray] | np.ndarray,
            policy: ScriptedPushPolicy | None = None, steps: int = 0) -> Trajectory:
    """Run from `start`: either replay `actions`, or ask `policy` for `steps` actions."""
    state = sim.set_state(start)
    frames, states, acts = [sim.render()], [state.vector], []
    n = steps if policy is not None else len(actions)  # type: ignore[arg-type]
    for t in range(n):
        a = policy.act(state) if policy is not None else np.asarray(actions[t], dtype=np.float32)  # type: ignore[index]
        state = sim.step(a)
        frames.append(sim.render())
        states.append(state.vector)
        acts.append(a)
    return Trajectory(np.stack(frames), np.asarray(acts, np.float32).reshape(n, 2),
                      np.asarray(states, np.float32))


def generate_episode(seed: np.random.SeedSequence | int, steps: int, stride: int, image_size: int,
                     sim: PushTSim | None = None) -> Trajectory:
    """One episode from a random start pose; the same seed gives the same episode on any machine."""
    rng = np.random.default_rng(seed)
    sim = sim or PushTSim(image_size=image_size, stride=stride)
    start = sim.reset(rng)
    return rollout(sim, start, [], policy=ScriptedPushPolicy(rng), steps=steps)


def episode_seeds(seed: int, episodes: int) -> list[np.random.SeedSequence]:
    return np.random.SeedSequence(seed).spawn(episodes)


def block_moving_share(states: np.ndarray, ends: np.ndarray) -> float:
    """Share of model steps in which the block moves > 1 px or turns > 0.02 rad."""
    moved, total, start = 0, 0, 0
    for end in ends:
        s = states[start:end]
        dpos = np.linalg.norm(np.diff(s[:, 2:4], axis=0), axis=1)
        dang = np.abs((np.diff(s[:, 4]) + np.pi) % (2 * np.pi) - np.pi)
        moved += int(((dpos > 1.0) | (dang > 0.02)).sum())
        total += len(s) - 1
        start = end
    return moved / max(total, 1)


_WORKER_SIM: PushTSim | None = None


def _worker(args: tuple[np.random.SeedSequence, int, int, int]) -> Trajectory:
    global _WORKER_SIM
    seed, steps, stride, size = args
    if _WORKER_SIM is None:
        _WORKER_SIM = PushTSim(image_size=size, stride=stride)
    return generate_episode(seed, steps, stride, size, sim=_WORKER_SIM)


def generate_dataset(cfg: GeneratorConfig, out: str | Path, progress: bool = True) -> dict[str, float]:
    """Generate `cfg.episodes` episodes with `cfg.workers` processes and write them to `out` atomically."""
    jobs = [(s, cfg.steps, cfg.stride, cfg.image_size) for s in episode_seeds(cfg.seed, cfg.episodes)]
    ctx = mp.get_context("spawn" if cfg.workers > 1 else "fork")
    with ctx.Pool(cfg.workers) as pool:
        trajs = list(progress_bar(pool.imap(_worker, jobs, chunksize=8), total=len(jobs), disable=not progress,
                                  desc="pusht episodes", unit="ep"))
    frames = np.concatenate([t.frames for t in trajs])
    actions = np.concatenate([np.vstack([t.actions, np.zeros((1, 2), np.float32)]) for t in trajs])
    states = np.concatenate([t.states for t in trajs])
    ends = np.cumsum([len(t.frames) for t in trajs])
    share = block_moving_share(states, ends)
    meta = DatasetMeta(action_names=ACTION_NAMES, action_units=ACTION_UNITS, fps=10.0 / cfg.stride,
                       frame_stride=cfg.stride, action_relative=True,
                       action_low=(-MAX_MOVE,) * len(ACTION_NAMES), action_high=(MAX_MOVE,) * len(ACTION_NAMES),
                       info={"generator": GENERATOR, "seed": cfg.seed, "steps": cfg.steps,
                             "image_size": cfg.image_size, "block_moving_share": share,
                             "state_names": list(STATE_NAMES)})
    write_dataset(out, frames, actions, ends, meta, state=states)
    return {"episodes": cfg.episodes, "frames": len(frames), "block_moving_share": share}
