"""The action contract: what a model's actions mean to the robot that executes them.

A plan's actions are numbers in the training data's units; a robot needs to know those units, whether a
number is a move or a target, how long each action is held, and the range the data covered. The trainer
records these facts from the dataset's metadata (`DatasetMeta`) into the checkpoint; the server reports them
in `/v1/info` (`action_contract`) and plans within the recorded bounds by default.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from cape.bounds import check_bounds
from cape.data.format import transition_rows

if TYPE_CHECKING:
    from cape.data.format import Dataset


@dataclass(frozen=True)
class ActionContract:
    """Units, control period and range of a model's actions (names live in `CapeConfig.action_names`)."""

    units: str
    relative: bool | None  # True: a move from the current pose; False: an absolute target; None: not recorded
    hold_steps: int  # simulator/recorder steps each action is held (the data's frame stride)
    fps: float  # model steps per second of the recorded data
    low: tuple[float, ...]  # (A,) raw-unit lower bounds: the default CEM bounds
    high: tuple[float, ...]  # (A,)
    frame_size: tuple[int, int] | None = None  # (H, W) of the training frames, before the model's resize
    # the registered environment (`cape data ENV`) the training data came from; None: imported or unknown data
    env: str | None = None

    def __post_init__(self) -> None:
        if self.hold_steps < 1 or not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"hold_steps={self.hold_steps} must be >= 1 and fps={self.fps} finite and > 0")
        check_bounds(self.low, self.high, "action contract bounds")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionContract:
        size = data.get("frame_size")
        return cls(units=str(data["units"]), relative=data.get("relative"), hold_steps=int(data["hold_steps"]),
                   fps=float(data["fps"]), low=tuple(float(x) for x in data["low"]),
                   high=tuple(float(x) for x in data["high"]),
                   frame_size=tuple(int(x) for x in size) if size is not None else None, env=data.get("env"))


def dataset_contract(ds: Dataset) -> ActionContract:
    """The contract of a dataset: its recorded bounds, or else the range its actions cover."""
    meta = ds.meta
    if meta.action_low is not None and meta.action_high is not None:
        low, high = meta.action_low, meta.action_high
    else:
        used = transition_rows(ds.num_frames, ds.episode_ends)
        low, high = ds.actions[used].min(axis=0).tolist(), ds.actions[used].max(axis=0).tolist()
    h, w = ds.frame_shape[:2]
    return ActionContract(meta.action_units, meta.action_relative, meta.frame_stride, meta.fps,
                          tuple(map(float, low)), tuple(map(float, high)), (int(h), int(w)))
