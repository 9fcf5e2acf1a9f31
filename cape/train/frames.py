"""Every frame of a dataset at the encoder's input, prepared once for a training run."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cape.data.format import Dataset
from cape.model import CapeModel

__all__ = ["FrameSource", "resize_frames"]


class FrameSource:
    """Per-frame inputs of the whole dataset, prepared once: resized frames, or frozen-encoder features."""

    def __init__(self, model: CapeModel, ds: Dataset, batch: int = 256) -> None:
        frames = torch.from_numpy(ds.all_frames())
        size = model.config.image_size
        self.features = model.encoder.frozen
        parts = []
        with torch.no_grad():
            for i in range(0, len(frames), batch):
                chunk = frames[i:i + batch]
                if self.features:  # frozen encoder: each frame encoded once, reused every epoch
                    parts.append(model.features(chunk).half())
                else:
                    parts.append(resize_frames(chunk, size))
        self.data = torch.cat(parts)

    def __getitem__(self, index: torch.Tensor) -> torch.Tensor:
        x = self.data[index]
        return x.float() if self.features else x


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """(B, h, w, 3) uint8 -> (B, size, size, 3) uint8, as `CapeModel.preprocess` resizes (antialiased bilinear)."""
    if frames.shape[1:3] == (size, size):
        return frames
    x = F.interpolate(frames.permute(0, 3, 1, 2).float(), size=(size, size), mode="bilinear", antialias=True,
                      align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
