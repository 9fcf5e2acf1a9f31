"""CAPE — Contrastive Action-conditioned Parallel Encoding: a world model for planning robot actions."""

from pathlib import Path

from cape.allocator import keep_freed_memory
from cape.checkpoint import load_checkpoint, save_checkpoint
from cape.config import CapeConfig
from cape.model import CapeModel, Context

# The bundled demo checkpoint (trained on generated PushT data; see docs/training.md).
DEMO_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "demo.safetensors"

__all__ = [
    "DEMO_CHECKPOINT",
    "CapeConfig",
    "CapeModel",
    "Context",
    "keep_freed_memory",
    "load_checkpoint",
    "save_checkpoint",
]
__version__ = "0.1.0"
