"""CAPE — Contrastive Action-conditioned Parallel Encoding: a world model for planning robot actions."""

from pathlib import Path

from cape.allocator import keep_freed_memory
from cape.checkpoint import load_checkpoint, save_checkpoint
from cape.config import CapeConfig
from cape.model import CapeModel, Context

# The bundled demo checkpoint (trained on generated PushT data; see docs/training.md).
DEMO_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "demo.safetensors"
# The models a server serves when neither CAPE_CHECKPOINT nor CAPE_CHECKPOINTS is set (scripts/serve, the
# docker image), by name; the first is the default. The Meta-World arm model joins as
# "arm": assets/arm_demo.safetensors once it is trained and bundled (docs/service.md, "Several models").
BUNDLED_MODELS: dict[str, Path] = {"pusht": DEMO_CHECKPOINT}

__all__ = [
    "BUNDLED_MODELS",
    "DEMO_CHECKPOINT",
    "CapeConfig",
    "CapeModel",
    "Context",
    "keep_freed_memory",
    "load_checkpoint",
    "save_checkpoint",
]
__version__ = "0.1.0"
