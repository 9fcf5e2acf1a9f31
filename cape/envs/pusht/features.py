"""PushT's derived state features: the T's three keypoints (bar ends, stem tip) in workspace px.

They carry the block's angle as positions, which a conv encoder reads far better than sin/cos of the angle
(docs/evaluation.md, the keypoint runs); a dataset with PushT's full state layout gets them as extra state-head
targets (`cape.state`), one with the pusher's xy alone (`cape data pusht --state agent`) does not.
"""

from __future__ import annotations

import numpy as np
from cape_sims.pusht import GENERATOR, STATE_NAMES, block_points

from cape.state import Derived, register_derived

__all__ = ["KEYPOINT_NAMES", "T_KEYPOINTS", "keypoint_features"]

# in the block's own frame (px), as gym-pusht draws the T: they pin its pose
T_KEYPOINTS = {"bar_left": (-60.0, 15.0), "bar_right": (60.0, 15.0), "stem_tip": (0.0, 120.0)}
KEYPOINT_NAMES = tuple(f"{k}_{axis}" for k in T_KEYPOINTS for axis in ("x", "y"))


def keypoint_features(state: np.ndarray) -> np.ndarray:
    """state (N, 5) in `STATE_NAMES` order -> (N, 6): the T's keypoints x, y (`KEYPOINT_NAMES` order)."""
    pts = block_points(state[:, 2:4], state[:, 4], np.asarray(list(T_KEYPOINTS.values())))
    return pts.reshape(len(state), -1)


register_derived(GENERATOR, Derived(STATE_NAMES, KEYPOINT_NAMES, keypoint_features))
