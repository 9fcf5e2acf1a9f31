"""Per-dimension action limits: the one `Bounds` type, and the one rule every limit obeys (`check_bounds`).

The rule (matching non-empty (A,) vectors, finite, low <= high) is checked here for every holder of limits:
the planner's `Bounds`, a checkpoint's `ActionContract`, and the server's request validation (whose wire
model, `cape_client.wire.ActionBounds`, only types the fields: the client package cannot import cape).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cape.errors import CapeInputError

__all__ = ["Bounds", "check_bounds"]


def check_bounds(low: Sequence[float] | np.ndarray | torch.Tensor, high: Sequence[float] | np.ndarray | torch.Tensor,
                 field: str = "bounds") -> None:
    """Raise `CapeInputError(field)` unless low and high are matching (A,) vectors, finite, with low <= high."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if lo.shape != hi.shape or lo.ndim != 1 or lo.size == 0:
        raise CapeInputError(f"{field} low {lo.shape} and high {hi.shape} must be matching (A,) vectors, "
                             "one value per action dimension", field)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise CapeInputError(f"{field} contain NaN or Inf", field)
    if (lo > hi).any():
        i = int(np.nonzero(lo > hi)[0][0])
        raise CapeInputError(f"{field}: low[{i}]={float(lo[i])} > high[{i}]={float(hi[i])}", field)


@dataclass(frozen=True)
class Bounds:
    """Per-dimension action limits in raw units (tensors or sequences of floats)."""

    low: torch.Tensor  # (A,)
    high: torch.Tensor  # (A,)

    def __post_init__(self) -> None:
        # Accept lists so callers (and the wire format) need not build tensors themselves.
        object.__setattr__(self, "low", torch.as_tensor(self.low, dtype=torch.float32))
        object.__setattr__(self, "high", torch.as_tensor(self.high, dtype=torch.float32))
        check_bounds(self.low, self.high)

    @classmethod
    def symmetric(cls, limit: float, dims: int) -> Bounds:
        """[-limit, limit] on every one of `dims` dimensions."""
        return cls(torch.full((dims,), -float(limit)), torch.full((dims,), float(limit)))
