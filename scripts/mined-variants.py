"""Issue 24 diagnostic: could another metric mine frames that differ from the target only in the block's angle?

On a dataset with the full state column (`cape data pusht --state full`): for 512 random targets, the nearest
frame of another episode over the whole file under several metrics, and the median pusher, block and angle
distances of what each picks. The metrics: the projected tokens (as `--mined-negatives`), the state tokens,
the state tokens minus a cubic fit on the pusher's xy (the robot's state, which a real dataset records), and
each of those within 15 px of the target's pusher. Also: how many frames of other episodes share both the
pusher (< 15 px) and the block (< 20 px) with a target, the pairs that differ in little but the angle.

    PYTHONPATH=. python scripts/mined-variants.py --checkpoint cape/assets/pusht_pixels.safetensors --data D
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from mined_common import state_medians

from cape.checkpoint import load_model
from cape.data.format import open_dataset
from cape.train.frames import FrameSource


def tokens(model, frames: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(F, S, S, 3) uint8 -> state tokens z (F, d) and projected tokens u (F, p)."""
    z, u = [], []
    with torch.no_grad():
        for i in range(0, len(frames), 256):
            s = model.encode_state(model.context(frames[i:i + 256]))
            z.append(s.float().numpy())
            u.append(model.project(s).float().numpy())
    return np.concatenate(z), np.concatenate(u)


def pusher_residual(z: np.ndarray, pusher: np.ndarray) -> np.ndarray:
    """z minus its least-squares fit on a cubic polynomial of the pusher's xy."""
    x, y = ((pusher - pusher.mean(0)) / 100).T
    basis = np.stack([np.ones_like(x), x, y, x * y, x ** 2, y ** 2, x ** 3, y ** 3, x ** 2 * y, x * y ** 2], 1)
    return z - basis @ np.linalg.lstsq(basis, z, rcond=None)[0]


def nearest(x: np.ndarray, targets: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """For each target, the allowed frame of highest cosine similarity."""
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    return np.where(allowed, x[targets] @ x.T, -np.inf).argmax(1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--targets", type=int, default=512)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    model, ds = load_model(args.checkpoint, 2), open_dataset(args.data)
    names = list(ds.meta.info["state_names"])
    col = {n: i for i, n in enumerate(names)}
    state, episode = ds.state, np.repeat(np.arange(ds.num_episodes), np.diff(ds.episode_ends, prepend=0))
    z, u = tokens(model, FrameSource(model, ds).data)
    pusher, block = state[:, [col["agent_x"], col["agent_y"]]], state[:, [col["block_x"], col["block_y"]]]
    targets = np.random.default_rng(0).choice(len(z), args.targets, replace=False)
    other = episode[targets][:, None] != episode[None, :]
    near = other & (np.linalg.norm(pusher[targets][:, None] - pusher[None], axis=2) < 15)
    same_block = near & (np.linalg.norm(block[targets][:, None] - block[None], axis=2) < 20)
    rows = {name: state_medians(state, names, targets, nearest(x, targets, allowed))
            for name, x, allowed in [("projected tokens", u, other), ("state tokens", z, other),
                                     ("state tokens - pusher fit", pusher_residual(z, pusher), other),
                                     ("projected tokens, pusher < 15 px", u, near),
                                     ("state tokens - pusher fit, pusher < 15 px", pusher_residual(z, pusher), near)]}
    for name, r in rows.items():
        print(f"{name:44s} " + "  ".join(f"{k} {v:6.1f}" for k, v in r.items()))
    counts = {"frames": len(z), "same_pusher_per_target": float(near.sum(1).mean()),
              "same_pusher_and_block_per_target": float(same_block.sum(1).mean()),
              "targets_with_a_same_pusher_and_block_frame": float((same_block.sum(1) > 0).mean())}
    print(counts)
    if args.json:
        args.json.write_text(json.dumps({"checkpoint": str(args.checkpoint), "data": str(args.data),
                                         "nearest": rows, **counts}, indent=2))


if __name__ == "__main__":
    main()
