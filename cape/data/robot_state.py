"""Is a dataset's state the robot's own? The test behind refusing a dynamics head that cannot see objects.

Real robot datasets record the robot's joints, gripper or end effector, and nothing of the objects it moves
(lerobot/pusht: the pusher's xy). Such a state changes as the action says: its step is a linear function of
the state and the action (a relative move adds, an absolute target replaces). A dynamics head over it rolls
out the robot alone, and planning on it drives the robot to where the goal frame has it: a straight line.
An object's step is not linear in the action (it moves only on contact), so any object in the state fails it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ROBOT_R2", "ActionExplained", "action_explained"]

ROBOT_R2 = 0.9  # every state dimension's step explained at least this well by (state, action): the robot's own
MAX_ROWS = 50_000  # transitions fitted: plenty for a linear map of a few dimensions, fast on any dataset


@dataclass(frozen=True)
class ActionExplained:
    """How well a linear map of (s_t, a_t) predicts each state dimension's step s_{t+1} - s_t."""

    names: tuple[str, ...]
    r2: tuple[float, ...]  # per state dimension, 1.0 for one that never changes

    @property
    def robot_only(self) -> bool:
        """Every dimension moves as the action says: no object is in this state."""
        return bool(self.r2) and min(self.r2) >= ROBOT_R2

    def describe(self) -> str:
        return ", ".join(f"{n} {r:.2f}" for n, r in zip(self.names, self.r2, strict=True))


def action_explained(state: np.ndarray, actions: np.ndarray, episode_ends: np.ndarray,
                     names: tuple[str, ...]) -> ActionExplained:
    """state (N, S), actions (N, A) (row t leads from t to t + 1), episode_ends (E,) -> the R² of each step."""
    has_next = np.ones(len(state), dtype=bool)
    has_next[np.asarray(episode_ends) - 1] = False
    rows = np.flatnonzero(has_next)
    if len(rows) > MAX_ROWS:
        rows = rows[np.linspace(0, len(rows) - 1, MAX_ROWS).astype(np.int64)]
    s, a = state[rows].astype(np.float64), actions[rows].astype(np.float64)
    step = state[rows + 1].astype(np.float64) - s
    x = np.concatenate([s, a, np.ones((len(rows), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(x, step, rcond=None)
    residual = ((step - x @ coef) ** 2).sum(0)
    total = ((step - step.mean(0)) ** 2).sum(0)
    r2 = np.where(total > 1e-12, 1.0 - residual / np.maximum(total, 1e-12), 1.0)
    return ActionExplained(tuple(names), tuple(float(v) for v in r2))
