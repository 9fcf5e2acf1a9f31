"""What the picture scripts (show-keypoints.py, show-recon.py) share: their arguments, and the held-out
block-moving episodes they draw, with the frames the simulator renders at each start."""

from __future__ import annotations

import argparse

import numpy as np

from cape.checkpoint import load_checkpoint
from cape.envs import get_env
from cape.eval.episodes import GoalEpisode, moving_episodes, start_frames
from cape.eval.sources import data_image_size
from cape.model import CapeModel


def picture_parser(doc: str) -> argparse.ArgumentParser:
    """checkpoint, --out (the PNG), --env, --seed (of the held-out episodes) and --episodes (columns)."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", required=True)
    p.add_argument("--env", default="pusht")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--episodes", type=int, default=8)
    return p


def held_out(path: str, env_name: str, seed: int, episodes: int) -> tuple[CapeModel, list[GoalEpisode], np.ndarray]:
    """(the model, the seed's first block-moving episodes, their start frames (E, h, w, 3) uint8), rendered at the
    side of the model's training data."""
    model = load_checkpoint(path)
    env = get_env(env_name)(data_image_size(model, None))
    eps = moving_episodes(env, seed, episodes)
    return model, eps, start_frames(env, eps)
