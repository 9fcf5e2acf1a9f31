#!/usr/bin/env python
"""How well a model's state head reads PushT frames: median and p90 errors of the pose it reads
(`CapeModel.read_pose`, the state the `dynamics` cost space starts from) on held-out goal frames.

    python scripts/read-errors.py cape/assets/demo.safetensors --seed 2 --episodes 100
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cape.checkpoint import load_checkpoint
from cape.envs import get_env
from cape.eval.cli_support import data_image_size
from cape.eval.episodes import make_episodes
from cape.sim.pusht import STATE_NAMES, angle_diff


def errors(path: str, seed: int, episodes: int) -> dict[str, tuple[float, float]]:
    model = load_checkpoint(path)
    env = get_env("pusht")(data_image_size(model, None))
    eps = make_episodes(env, seed, episodes)
    frames = torch.from_numpy(np.stack([e.goal_frame for e in eps]))
    truth = np.stack([e.goal.vector for e in eps])
    with torch.no_grad():
        pose = model.read_pose(model.encode_state(model.context(frames)), STATE_NAMES).double().numpy()
    out = {"pusher_px": np.linalg.norm(pose[:, :2] - truth[:, :2], axis=1),
           "block_px": np.linalg.norm(pose[:, 2:4] - truth[:, 2:4], axis=1),
           "angle_deg": np.degrees([angle_diff(a, b) for a, b in zip(pose[:, 4], truth[:, 4], strict=True)])}
    return {k: (float(np.median(v)), float(np.percentile(v, 90))) for k, v in out.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--episodes", type=int, default=100)
    args = p.parse_args()
    torch.set_num_threads(1)
    for path in args.checkpoints:
        e = errors(path, args.seed, args.episodes)
        print(path, "  ".join(f"{k} median {m:.1f} p90 {q:.1f}" for k, (m, q) in e.items()))


if __name__ == "__main__":
    main()
