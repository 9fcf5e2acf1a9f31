"""Episode GIFs (current frame | goal), written the same way by `cape eval mpc --gif` and the runners."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

__all__ = ["add_frame", "save_gif"]


def save_gif(path: Path, frames: list[np.ndarray], scale: int = 2, ms: int = 300) -> Path:
    """Frames (h, w, 3) uint8 as an animated GIF, upscaled `scale` times (nearest) for viewing; `ms` per frame."""
    if not frames:
        raise ValueError(f"{path}: no frames to write")
    images = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=ms, loop=0)
    return path


def add_frame(frames: list[np.ndarray] | None, frame: np.ndarray, goal: np.ndarray) -> None:
    """Append the GIF frame `frame | goal` (side by side) to `frames`; None: no GIF is being recorded."""
    if frames is not None:
        frames.append(np.concatenate([frame, goal], axis=1))
