"""What the mined-negative diagnostics (scripts/mined-*.py) share: how far a picked frame is from its target."""

from __future__ import annotations

import numpy as np


def state_medians(state: np.ndarray, names: list[str], targets: np.ndarray, picked: np.ndarray) -> dict[str, float]:
    """Median pusher and block distances (px) and block turn (degrees) between frames `targets` and `picked`,
    read from a PushT state column (the simulator's state, used only to score)."""
    col = {n: i for i, n in enumerate(names)}

    def apart(x: str, y: str) -> float:
        return float(np.median(np.hypot(*(state[targets][:, [col[x], col[y]]] - state[picked][:, [col[x], col[y]]]).T)))

    turn = np.angle(np.exp(1j * (state[targets, col["block_angle"]] - state[picked, col["block_angle"]])))
    return {"pusher_px": apart("agent_x", "agent_y"), "block_px": apart("block_x", "block_y"),
            "angle_deg": float(np.degrees(np.median(np.abs(turn))))}
