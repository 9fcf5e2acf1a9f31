"""CAPE — Contrastive Action-conditioned Parallel Encoding: a world model for planning robot actions."""

from pathlib import Path

from cape.allocator import keep_freed_memory
from cape.checkpoint import ASSETS, load_checkpoint, save_checkpoint
from cape.config import CapeConfig
from cape.model import CapeModel, Context

# The bundled PushT model, served as `pusht`: learned from frames, actions and the pusher's xy alone (no object
# pose); plans with CEM over 8 keypoints learnt from the frames (docs/training.md, docs/evaluation.md "Session 21").
# The model that learned from the block's pose is a reference under checkpoints/ (not packaged).
PUSHT_CHECKPOINT = ASSETS / "pusht_pixels.safetensors"
# The bundled arm model (Meta-World reach/push, 4-D end-effector actions; docs/arm.md, docs/training.md).
ARM_CHECKPOINT = ASSETS / "arm_demo.safetensors"
# The models a server serves when neither CAPE_CHECKPOINT nor CAPE_CHECKPOINTS is set (scripts/serve, the
# docker image), by name; the first is the default (docs/service.md, "Several models").
BUNDLED_MODELS: dict[str, Path] = {"pusht": PUSHT_CHECKPOINT, "arm": ARM_CHECKPOINT}

__all__ = [
    "ARM_CHECKPOINT",
    "BUNDLED_MODELS",
    "PUSHT_CHECKPOINT",
    "CapeConfig",
    "CapeModel",
    "Context",
    "keep_freed_memory",
    "load_checkpoint",
    "save_checkpoint",
]
__version__ = "0.1.0"
