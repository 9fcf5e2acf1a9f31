#!/usr/bin/env python
"""How well a model's state head reads an environment's frames: median and p90 of the goal errors
(`Env.goal_errors`: PushT's pusher/block px and angle; the arm's hand/puck cm) of the state it reads
(`CapeModel.read_pose`, the state the `dynamics` cost space starts from) on held-out goal frames.

    python scripts/read-errors.py checkpoints/pusht_block_pose.safetensors --seed 2 --episodes 100
    python scripts/read-errors.py cape/assets/arm_demo.safetensors --env metaworld-push --goal-steps 20
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cape.checkpoint import load_checkpoint
from cape.envs import get_env
from cape.eval.episodes import GOAL_STEPS, make_episodes
from cape.eval.sources import data_image_size


def errors(path: str, env_name: str, seed: int, episodes: int, goal_steps: int) -> dict[str, tuple[float, float]]:
    model = load_checkpoint(path)
    env = get_env(env_name)(data_image_size(model, None))
    eps = make_episodes(env, seed, episodes, goal_steps)
    frames = torch.from_numpy(np.stack([e.goal_frame for e in eps]))
    with torch.no_grad():
        pose = model.read_pose(model.encode_state(model.context(frames)), env.spec.state_names).double().numpy()
    rows = [env.goal_errors(env.state_from(p), e.goal) for p, e in zip(pose, eps, strict=True)]
    return {k: (float(np.median([r[k] for r in rows])), float(np.percentile([r[k] for r in rows], 90)))
            for k in env.spec.error_names}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--env", default="pusht")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--goal-steps", type=int, default=GOAL_STEPS)
    args = p.parse_args()
    torch.set_num_threads(1)
    for path in args.checkpoints:
        e = errors(path, args.env, args.seed, args.episodes, args.goal_steps)
        print(path, "  ".join(f"{k} median {m:.2f} p90 {q:.2f}" for k, (m, q) in e.items()))


if __name__ == "__main__":
    main()
