#!/usr/bin/env python
"""Where a model's keypoint net puts its points (`cape fit-keypoints`): held-out start frames (top row) and goal
frames (bottom) of block-moving episodes, each point drawn as a coloured dot, the same colour for the same point
in every frame, as one PNG. The frames come from the environment's held-out episodes (the simulator renders them;
nothing else of it is read).

    python scripts/show-keypoints.py runs/s19/kp16_dyn.safetensors --out keypoints.png --seed 2 --episodes 8
"""

from __future__ import annotations

import colorsys

import numpy as np
import torch
from picture_common import held_out, picture_parser
from PIL import Image, ImageDraw

SIDE = 192  # px per frame in the picture


def drawn(frame: np.ndarray, points: np.ndarray) -> Image.Image:
    """frame (h, w, 3) uint8, points (K, 2) in [-1, 1] -> the frame at SIDE px with a dot per point."""
    img = Image.fromarray(frame).resize((SIDE, SIDE), Image.BILINEAR)
    pen = ImageDraw.Draw(img)
    for k, (x, y) in enumerate(points):
        r, g, b = colorsys.hsv_to_rgb(k / len(points), 0.9, 0.9)
        cx, cy = (x + 1) / 2 * SIDE, (y + 1) / 2 * SIDE
        colour = (int(255 * r), int(255 * g), int(255 * b))
        pen.ellipse((cx - 4, cy - 4, cx + 4, cy + 4), fill=colour, outline=(0, 0, 0))
    return img


def main() -> None:
    args = picture_parser(__doc__).parse_args()
    model, eps, starts = held_out(args.checkpoint, args.env, args.seed, args.episodes)
    sheet = Image.new("RGB", (SIDE * len(eps), 2 * SIDE))
    for row, frames in enumerate((starts, np.stack([e.goal_frame for e in eps]))):
        with torch.no_grad():
            points = model.context(torch.from_numpy(frames)).keypoints.float().numpy()
        for i, (f, pts) in enumerate(zip(frames, points, strict=True)):
            sheet.paste(drawn(f, pts), (i * SIDE, row * SIDE))
    sheet.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
