"""Issue 24 diagnostic: what `cape train --mined-negatives` picks, scored with the simulator's state.

On a dataset with the full state column (`cape data pusht --state full`; the state is used only to score):
for each target frame, the mined negative (the pool's nearest other-episode frame in the model's tokens) and a
random other-episode frame of the pool, and the median distance of each to the target in the pusher's
position (px), the block's position (px) and the block's angle (degrees).

    PYTHONPATH=. python scripts/mined-check.py --checkpoint cape/assets/pusht_pixels.safetensors \\
        --data /tmp/pusht_full_seed2.safetensors --targets 512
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
from cape.train.mined_negatives import MAX_COUNT, MinedConfig, MinedNegatives


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--targets", type=int, default=512, help=f"frames to mine for, at most {MAX_COUNT}")
    p.add_argument("--pool", type=int, default=MinedConfig.pool)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    model = load_model(args.checkpoint, 1)
    ds = open_dataset(args.data)
    names = list(ds.meta.info["state_names"])
    mined = MinedNegatives(model, FrameSource(model, ds).data, ds, list(range(ds.num_episodes)),
                           MinedConfig(count=args.targets, pool=args.pool), args.seed)
    targets = torch.randperm(ds.num_frames, generator=torch.Generator().manual_seed(args.seed))[:args.targets]
    nearest = mined.nearest(targets, step=0).numpy()  # count = targets: every target is mined for
    if len(nearest) != len(targets):
        raise SystemExit("some targets' pool holds only their own episode: pass more episodes or a larger --pool")
    same = mined.episode_of[targets][:, None] == mined.episode_of[mined.pool_index][None, :]
    rng = np.random.default_rng(args.seed)
    other = np.array([rng.choice(mined.pool_index[~row].numpy()) for row in same])
    state, t = ds.state, targets.numpy()
    out = {"mined": state_medians(state, names, t, nearest), "random": state_medians(state, names, t, other)}
    for k, v in out.items():
        print(f"{k:7s} " + "  ".join(f"{n} {x:6.1f}" for n, x in v.items()))
    if args.json:
        args.json.write_text(json.dumps({"checkpoint": str(args.checkpoint), "data": str(args.data),
                                         "targets": args.targets, "pool": args.pool, **out}, indent=2))


if __name__ == "__main__":
    main()
