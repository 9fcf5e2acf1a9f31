#!/usr/bin/env python
"""What a model's frame decoder redraws: held-out goal frames (top row, at the decoder's size) above the frames
redrawn from their state tokens (middle) and from the predictions after the recorded actions (bottom), as one
PNG. The frames come from the environment's held-out episodes (the simulator renders them; nothing else of it
is read).

    python scripts/show-recon.py runs/pixels_patch/model.safetensors --out recon.png --seed 2 --episodes 8
"""

from __future__ import annotations

import numpy as np
import torch
from picture_common import held_out, picture_parser
from PIL import Image

from cape.config import COLOUR_CHANNELS


def rows(path: str, env_name: str, seed: int, episodes: int) -> np.ndarray:
    """(3 x S, episodes x S, 3) uint8: goal frames, redrawn from the goal's token, redrawn from the prediction."""
    model, eps, starts = held_out(path, env_name, seed, episodes)
    goals = torch.from_numpy(np.stack([e.goal_frame for e in eps]))
    actions = model.normalize_actions(torch.from_numpy(np.stack([e.recorded for e in eps])).float())
    with torch.no_grad():
        own = model.reconstruct(model.encode_state(model.context(goals)))
        ahead = model.reconstruct(model.predict(model.context(torch.from_numpy(starts)), actions)[:, -1])
    size = own.shape[-1]
    mean, std = (torch.tensor(v).view(1, 3, 1, 1) for v in (model.encoder.mean, model.encoder.std))
    drawn = [((x[:, :COLOUR_CHANNELS] * std + mean).clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()
             for x in (own, ahead)]  # the colour channels (a `recon_orient` decoder draws 3 more)
    shown = np.stack([np.asarray(Image.fromarray(g).resize((size, size), Image.BILINEAR)) for g in goals.numpy()])
    return np.concatenate([np.concatenate(list(r), axis=1) for r in (shown, *drawn)], axis=0)


def main() -> None:
    p = picture_parser(__doc__)
    p.add_argument("--scale", type=int, default=4)
    args = p.parse_args()
    grid = rows(args.checkpoint, args.env, args.seed, args.episodes)
    Image.fromarray(grid).resize((grid.shape[1] * args.scale, grid.shape[0] * args.scale), Image.NEAREST).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
