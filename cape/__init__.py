"""CAPE — Contrastive Action-conditioned Parallel Encoding: a world model for planning robot actions."""

from pathlib import Path

from cape.allocator import keep_freed_memory
from cape.checkpoint import ASSETS, load_checkpoint, save_checkpoint
from cape.config import CapeConfig
from cape.model import CapeModel, Context

# The bundled demo checkpoint (trained on generated PushT data; see docs/training.md).
DEMO_CHECKPOINT = ASSETS / "demo.safetensors"
# The bundled arm model (Meta-World reach/push, 4-D end-effector actions; docs/arm.md, docs/training.md).
ARM_CHECKPOINT = DEMO_CHECKPOINT.with_name("arm_demo.safetensors")
# The bundled pixel-only PushT model: frames, actions and the pusher's xy, no object pose; plans with its inverse
# dynamics head (docs/evaluation.md "Session 15", docs/training.md run 9).
PIXELS_CHECKPOINT = DEMO_CHECKPOINT.with_name("pusht_pixels.safetensors")
# The models a server serves when neither CAPE_CHECKPOINT nor CAPE_CHECKPOINTS is set (scripts/serve, the
# docker image), by name; the first is the default (docs/service.md, "Several models").
BUNDLED_MODELS: dict[str, Path] = {"pusht": DEMO_CHECKPOINT, "arm": ARM_CHECKPOINT, "pusht-pixels": PIXELS_CHECKPOINT}

__all__ = [
    "ARM_CHECKPOINT",
    "BUNDLED_MODELS",
    "DEMO_CHECKPOINT",
    "PIXELS_CHECKPOINT",
    "CapeConfig",
    "CapeModel",
    "Context",
    "keep_freed_memory",
    "load_checkpoint",
    "save_checkpoint",
]
__version__ = "0.1.0"
