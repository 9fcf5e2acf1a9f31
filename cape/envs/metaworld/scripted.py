"""`cape data metaworld-reach | metaworld-push`: the scripted data policy for the Meta-World arm.

An episode is a sequence of segments of `SEGMENT_STEPS` model steps, each of one mode drawn with the task's
`Mix` weights, so the data covers both reaching and pushing and the moves in between:

- `expert`: Meta-World's shipped expert (`SawyerReachV3Policy` / `SawyerPushV3Policy`) towards the task's own
  random goal, with Gaussian noise `EXPERT_NOISE` on its hand moves. It reads only the current state, so a
  segment resumes the task where an earlier one left it;
- `wander`: the hand goes to a random waypoint of `WANDER_LOW`..`WANDER_HIGH` (random end-effector moves that
  stay over the table), the gripper effort random per segment;
- `approach`: the hand goes to a point beside or above the puck, `APPROACH_GAP` away, and hovers there:
  approaching the object without touching it.

Waypoint moves are proportional (gain drawn per segment) with noise, clipped to the action range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cape_sims.metaworld import ACTION_SCALE, MetaWorldSim

from cape.envs.base import Trajectory

__all__ = ["APPROACH_GAP", "EXPERT_NOISE", "MIXES", "MODES", "SEGMENT_STEPS", "WANDER_HIGH", "WANDER_LOW", "Mix",
           "ScriptedArmPolicy", "generate_episode"]

SEGMENT_STEPS = (4, 12)  # model steps per segment, drawn uniformly (inclusive)
EXPERT_NOISE = 0.1  # std of the noise on the expert's hand moves (action units)
WANDER_LOW, WANDER_HIGH = np.array([-0.25, 0.45, 0.06]), np.array([0.25, 0.9, 0.3])  # m: hand waypoints
APPROACH_GAP = (0.06, 0.12)  # m from the puck's centre: beyond its 2 cm radius and the fingers
MOVE_NOISE = 0.1  # std of the noise on waypoint moves (action units)
MODES = ("expert", "wander", "approach")


@dataclass(frozen=True)
class Mix:
    """The weights of the segment modes of one task (normalised when drawn)."""

    expert: float
    wander: float
    approach: float
    first: str | None = None  # the first segment's mode (None: drawn like the others)

    def __post_init__(self) -> None:
        weights = (self.expert, self.wander, self.approach)
        if min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"mode weights {weights}: must be >= 0 and not all 0")
        if self.first not in (None, *MODES):
            raise ValueError(f"first={self.first!r}: must be None or one of {MODES}")

    def draw(self, rng: np.random.Generator, first: bool = False) -> str:
        if first and self.first is not None:
            return self.first
        w = np.array([self.expert, self.wander, self.approach])
        return str(rng.choice(MODES, p=w / w.sum()))


# Push starts with the expert: it needs ~10 model steps to get behind the puck and lower the hand, so
# held-out goals a few model steps ahead (`cape eval mpc --goal-steps`) would otherwise seldom move the puck.
MIXES = {"reach-v3": Mix(expert=0.45, wander=0.4, approach=0.15),
         "push-v3": Mix(expert=0.55, wander=0.2, approach=0.25, first="expert")}


class ScriptedArmPolicy:
    """The segment schedule above: `act(sim)` gives the next model action (4,) in [-1, 1]."""

    def __init__(self, rng: np.random.Generator, mix: Mix) -> None:
        self.rng, self.mix = rng, mix
        self.left, self.mode = 0, ""  # no segment yet
        self.target, self.gain, self.grip = np.zeros(3), 1.0, 0.0

    def act(self, sim: MetaWorldSim) -> np.ndarray:
        if self.left == 0:
            self._new_segment(sim)
        self.left -= 1
        if self.mode == "expert":
            action = sim.expert_action()
            action[:3] += self.rng.normal(0.0, EXPERT_NOISE, 3)
            return np.clip(action, -1.0, 1.0)
        move = (self.target - sim.vector()[:3]) * self.gain / (ACTION_SCALE * sim.hold_steps)
        move += self.rng.normal(0.0, MOVE_NOISE, 3)
        return np.clip(np.append(move, self.grip), -1.0, 1.0)

    def _new_segment(self, sim: MetaWorldSim) -> None:
        rng = self.rng
        self.left = int(rng.integers(SEGMENT_STEPS[0], SEGMENT_STEPS[1] + 1))
        self.mode = self.mix.draw(rng, first=self.mode == "")
        self.gain = float(rng.uniform(0.3, 0.9))  # share of the gap closed per model step
        self.grip = float(rng.uniform(-1.0, 1.0))
        if self.mode == "wander":
            self.target = rng.uniform(WANDER_LOW, WANDER_HIGH)
        elif self.mode == "approach":
            self.target = _beside(sim.vector()[4:7], rng)


def _beside(puck: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A point `APPROACH_GAP` from the puck: on a random side at its height, or above it."""
    gap = rng.uniform(*APPROACH_GAP)
    if rng.random() < 0.3:
        return puck + np.array([0.0, 0.0, 0.03 + gap])
    angle = rng.uniform(0, 2 * np.pi)
    return puck + np.array([gap * np.cos(angle), gap * np.sin(angle), 0.05])


def generate_episode(sim: MetaWorldSim, seed: np.random.SeedSequence | int, steps: int, mix: Mix) -> Trajectory:
    """One episode of `steps` model steps from a random start; the same seed gives the same episode."""
    rng = np.random.default_rng(seed)
    sim.reset(rng)
    policy = ScriptedArmPolicy(rng, mix)
    frames, states, actions, full = [sim.render()], [sim.vector()], [], [sim.state()]
    for _ in range(steps):
        actions.append(policy.act(sim).astype(np.float32))
        full.append(sim.step(actions[-1]))
        states.append(full[-1].vector)
        frames.append(sim.render())
    return Trajectory(np.stack(frames), np.stack(actions), np.asarray(states, np.float32), tuple(full))
