"""`cape data ENV`: a dataset of an environment's scripted episodes (cape/envs), in the native format.

Each episode comes from its own `SeedSequence` spawned from the run's seed, so the same seed gives the same
dataset on any machine and with any number of workers. The dataset's metadata is the environment's action
contract (units, relative, bounds, hold steps, fps) and state names, so a model trained on it knows what its
actions mean (cape/contract.py).
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cape.data.format import DatasetMeta, write_dataset
from cape.envs import Env, Trajectory, get_env
from cape.envs.base import STATE_VIEWS, episode_seeds
from cape.progress import progress_bar

__all__ = ["GeneratorConfig", "episode_seeds", "generate_dataset", "moving_share"]


@dataclass(frozen=True)
class GeneratorConfig:
    episodes: int = 1000
    steps: int = 40  # model steps (actions) per episode
    stride: int | None = None  # simulator steps per model step (None: the environment's; PushT: 5, DINO-WM's)
    image_size: int = 96
    seed: int = 0
    workers: int = 2
    state: str = "full"  # the state column: "full" (every state name) or "agent" (the robot's own; STATE_VIEWS)

    def __post_init__(self) -> None:
        for name in ("episodes", "steps", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be >= 1")
        if self.stride is not None and self.stride < 1:
            raise ValueError(f"stride={self.stride}: must be >= 1")
        if self.state not in STATE_VIEWS:
            raise ValueError(f"state={self.state!r}: expected one of {list(STATE_VIEWS)}")
        if not 16 <= self.image_size <= 512:
            raise ValueError(f"image_size={self.image_size}: must be in [16, 512]")


def moving_share(env: Env, states: np.ndarray, ends: np.ndarray) -> float:
    """Share of model steps in which the task's objects move (`Env.moving_steps`), over episodes ending at `ends`."""
    moved, total, start = 0, 0, 0
    for end in ends:
        moved += int(env.moving_steps(states[start:end]).sum())
        total += end - start - 1
        start = end
    return moved / max(total, 1)


_WORKER_ENV: dict[tuple[str, int, int | None], Env] = {}  # one simulator per worker process


def _worker(args: tuple[str, np.random.SeedSequence, int, int | None, int]) -> Trajectory:
    name, seed, steps, stride, size = args
    key = (name, size, stride)
    if key not in _WORKER_ENV:
        _WORKER_ENV[key] = get_env(name)(size, stride)
    return _WORKER_ENV[key].scripted_episode(seed, steps)


def generate_trajectories(name: str, cfg: GeneratorConfig, progress: bool = True) -> list[Trajectory]:
    """`cfg.episodes` scripted episodes of environment `name`, in `cfg.workers` processes (1: this one)."""
    jobs = [(name, s, cfg.steps, cfg.stride, cfg.image_size) for s in episode_seeds(cfg.seed, cfg.episodes)]
    bar = {"total": len(jobs), "disable": not progress, "desc": f"{name} episodes", "unit": "ep"}
    if cfg.workers == 1:  # in-process: also the only way to reach an environment registered at run time
        return list(progress_bar(map(_worker, jobs), **bar))
    with mp.get_context("spawn").Pool(cfg.workers) as pool:
        return list(progress_bar(pool.imap(_worker, jobs, chunksize=8), **bar))


def generate_dataset(name: str, cfg: GeneratorConfig, out: str | Path, progress: bool = True) -> dict[str, float]:
    """Generate `cfg.episodes` episodes of environment `name` and write them to `out` atomically."""
    env = get_env(name)(cfg.image_size, cfg.stride)
    trajs = generate_trajectories(name, cfg, progress)
    frames = np.concatenate([t.frames for t in trajs])
    actions = np.concatenate([np.vstack([t.actions, np.zeros((1, t.actions.shape[1]), np.float32)]) for t in trajs])
    states = np.concatenate([t.states for t in trajs])
    ends = np.cumsum([len(t.frames) for t in trajs])
    share = moving_share(env, states, ends)
    spec, contract = env.spec, env.spec.contract(env.hold_steps)
    columns = spec.state_columns(cfg.state)  # the moving share above is the simulator's, whatever is recorded
    meta = DatasetMeta(action_names=spec.action_names, action_units=contract.units, fps=contract.fps,
                       frame_stride=contract.hold_steps, action_relative=contract.relative,
                       action_low=contract.low, action_high=contract.high,
                       info={"generator": spec.generator, "seed": cfg.seed, "steps": cfg.steps,
                             "image_size": cfg.image_size, "block_moving_share": share,
                             "state_view": cfg.state, "state_names": [spec.state_names[i] for i in columns]})
    write_dataset(out, frames, actions, ends, meta, state=np.ascontiguousarray(states[:, columns]))
    return {"episodes": cfg.episodes, "frames": len(frames), "block_moving_share": share}
