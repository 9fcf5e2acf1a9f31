"""Helpers shared by several test folders."""

from pathlib import Path

# The PushT model that learned from the simulator's block pose: the bundled `pusht` until the pixel-only model
# replaced it; kept in the repository as a reference (not packaged), with a state head and a dynamics head.
BLOCK_POSE_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "pusht_block_pose.safetensors"
