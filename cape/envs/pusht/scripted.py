"""Generate PushT trajectories with the real gym-pusht simulator and a noisy scripted policy.

The policy strings together segments — pushes from varied contact points (with lateral offsets that
turn the block), goal-directed pushes, holds and random walks — so the block moves and turns, and
successive segments switch contact. Actions are relative pusher moves in workspace px (docs/design.md §4).
`cape data pusht` runs it through cape/envs/recording.py, as every environment's (cape/envs/pusht/env.py).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator

import numpy as np
from cape_sims.pusht import PushTSim, PushTState

from cape.envs.base import Trajectory

MAX_MOVE = 80.0  # px per model step; the PD controller covers ~96 % of it in 5 sim steps
SEGMENTS = ("push", "goal_push", "rotate", "hold", "random_walk")
SEGMENT_P = (0.4, 0.2, 0.15, 0.1, 0.15)


Step = Callable[[PushTState], np.ndarray]


class ScriptedPushPolicy:
    """Noisy scripted pusher: samples a segment, then emits its relative moves one model step at a time."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.queue: deque[Step] = deque()

    def act(self, state: PushTState) -> np.ndarray:
        if not self.queue:
            self._plan_segment(state)
        move = self.queue.popleft()(state) + self.rng.normal(0.0, 3.0, 2)
        return np.clip(move, -MAX_MOVE, MAX_MOVE).astype(np.float32)

    def _plan_segment(self, state: PushTState) -> None:
        kind = SEGMENTS[self.rng.choice(len(SEGMENTS), p=SEGMENT_P)]
        rng = self.rng
        if kind == "hold":
            self.queue.extend([lambda s: np.zeros(2)] * int(rng.integers(1, 4)))
        elif kind == "random_walk":
            self.queue.extend([lambda s: rng.uniform(-60, 60, 2)] * int(rng.integers(2, 6)))
        else:
            direction, offset = self._push_geometry(kind, state)
            self._queue_push(direction, offset)

    def _push_geometry(self, kind: str, state: PushTState) -> tuple[np.ndarray, float]:
        """Push direction (unit) and lateral contact offset in px; larger offsets turn the block."""
        rng = self.rng
        if kind == "goal_push":
            goal = rng.uniform(100, 412, 2)
            delta = goal - state.block
            direction = delta / max(np.linalg.norm(delta), 1e-6)
        else:
            phi = rng.uniform(-np.pi, np.pi)
            direction = np.array([np.cos(phi), np.sin(phi)])
        offset = rng.uniform(25, 55) * rng.choice([-1, 1]) if kind == "rotate" else rng.uniform(-30, 30)
        return direction, offset

    def _queue_push(self, direction: np.ndarray, offset: float) -> None:
        rng = self.rng
        perp = np.array([-direction[1], direction[0]])
        standoff = rng.uniform(70, 100)

        def approach(s: PushTState) -> np.ndarray:
            return _toward(s.agent, s.block - standoff * direction + offset * perp, MAX_MOVE)

        speed = rng.uniform(15, 50)
        self.queue.extend([approach] * 3)
        self.queue.extend([lambda s: speed * direction] * int(rng.integers(2, 7)))


def clipped_move(agent: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(2,) relative pusher move from `agent` towards `target`, each dimension clipped to MAX_MOVE."""
    return np.clip(target - agent, -MAX_MOVE, MAX_MOVE)


def _toward(src: np.ndarray, dst: np.ndarray, limit: float) -> np.ndarray:
    delta = np.clip(dst, 15, 497) - src
    dist = np.linalg.norm(delta)
    return delta if dist <= limit else delta * (limit / dist)


def rollout(sim: PushTSim, start: PushTState, actions: Iterator[np.ndarray] | np.ndarray,
            policy: ScriptedPushPolicy | None = None, steps: int = 0) -> Trajectory:
    """Run from `start`: either replay `actions`, or ask `policy` for `steps` actions."""
    state = sim.set_state(start)
    frames, states, acts = [sim.render()], [state.vector], []
    n = steps if policy is not None else len(actions)  # type: ignore[arg-type]
    for t in range(n):
        a = policy.act(state) if policy is not None else np.asarray(actions[t], dtype=np.float32)  # type: ignore[index]
        state = sim.step(a)
        frames.append(sim.render())
        states.append(state.vector)
        acts.append(a)
    return Trajectory(np.stack(frames), np.asarray(acts, np.float32).reshape(n, 2),
                      np.asarray(states, np.float32))


def generate_episode(seed: np.random.SeedSequence | int, steps: int, stride: int, image_size: int,
                     sim: PushTSim | None = None) -> Trajectory:
    """One episode from a random start pose; the same seed gives the same episode on any machine."""
    rng = np.random.default_rng(seed)
    sim = sim or PushTSim(image_size=image_size, stride=stride)
    start = sim.reset(rng)
    return rollout(sim, start, [], policy=ScriptedPushPolicy(rng), steps=steps)
