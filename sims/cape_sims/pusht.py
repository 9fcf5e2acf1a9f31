"""The real gym-pusht simulator, wrapped at CAPE's model-step granularity.

One model step = `stride` simulator steps with the pusher's target held at `pusher + action`
(the action is a relative move in workspace pixels of the 512 x 512 arena).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WORKSPACE = 512.0
ACTION_NAMES = ("dx", "dy")
ACTION_UNITS = "px of the 512x512 PushT workspace (relative pusher target)"
# the `generator` that PushT datasets record in their metadata: a name in every dataset and checkpoint made
# so far (once the module of the generator), so it stays as it is
GENERATOR = "cape.data.pusht"
STATE_NAMES = ("agent_x", "agent_y", "block_x", "block_y", "block_angle")  # PushTState.vector's order
# gym-pusht's T in the block's own frame (px): the bar spans y 0-30, the stem y 30-120; its centre of mass.
T_COM = (0.0, 45.0)
SUCCESS_POS = 20.0  # DINO-WM: |(agent xy, block xy) - goal| < 20
SUCCESS_ANGLE = np.pi / 9


@dataclass(frozen=True)
class PushTState:
    """agent (x, y), block (x, y), block angle — the simulator's full pose (velocities are zeroed on reset)."""

    vector: np.ndarray  # (5,) float64

    @property
    def agent(self) -> np.ndarray:
        return self.vector[:2]

    @property
    def block(self) -> np.ndarray:
        return self.vector[2:4]

    @property
    def angle(self) -> float:
        return float(self.vector[4])


def block_points(block: np.ndarray, angle: np.ndarray, local: np.ndarray) -> np.ndarray:
    """block (N, 2) positions, angle (N,) -> the block-frame points local (K, 2) in workspace px (N, K, 2)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x, y = local[None, :, 0], local[None, :, 1]
    return np.stack([block[:, None, 0] + c * x - s * y, block[:, None, 1] + s * x + c * y], axis=-1)


def angle_diff(a: float, b: float) -> float:
    """Smallest absolute difference of two angles, in [0, pi]."""
    return float(abs((a - b + np.pi) % (2 * np.pi) - np.pi))


def reached(state: PushTState, goal: PushTState) -> bool:
    """DINO-WM's success test: position error (agent and block together) < 20 and block angle within pi/9."""
    pos_err = float(np.linalg.norm(np.concatenate([state.agent - goal.agent, state.block - goal.block])))
    return pos_err < SUCCESS_POS and angle_diff(state.angle, goal.angle) < SUCCESS_ANGLE


class PushTSim:
    """Headless gym-pusht at model-step granularity: `reset`, `set_state`, `step(action)`, `render()`."""

    def __init__(self, image_size: int = 96, stride: int = 5) -> None:
        from gym_pusht.envs import PushTEnv  # imports pygame and pymunk: only when a simulator is needed

        if image_size < 8 or stride < 1:
            raise ValueError(f"image_size={image_size} must be >= 8 and stride={stride} >= 1")
        self.stride = stride
        self.env = PushTEnv(obs_type="state", render_mode="rgb_array",
                            observation_width=image_size, observation_height=image_size)
        self.env.reset(seed=0)

    def reset(self, rng: np.random.Generator) -> PushTState:
        """A random start pose, drawn like gym-pusht's own reset but from `rng`."""
        vec = np.array([rng.integers(50, 450), rng.integers(50, 450), rng.integers(100, 400),
                        rng.integers(100, 400), rng.uniform(-np.pi, np.pi)], dtype=np.float64)
        return self.set_state(PushTState(vec))

    def set_state(self, state: PushTState) -> PushTState:
        """Place the simulator exactly at `state`: angle first, then position (gym-pusht's own order drifts)."""
        env = self.env
        env._setup()
        env.agent.position = state.agent.tolist()
        env.block.angle = state.angle
        env.block.position = state.block.tolist()
        env.space.step(env.dt)
        return self.state()

    def state(self) -> PushTState:
        env = self.env
        return PushTState(np.array([*env.agent.position, *env.block.position, env.block.angle], dtype=np.float64))

    def step(self, action: np.ndarray) -> PushTState:
        """action: (2,) relative pusher move in workspace px; holds the target for `stride` sim steps."""
        target = np.clip(np.asarray(self.env.agent.position) + np.asarray(action, dtype=np.float64), 0, WORKSPACE)
        for _ in range(self.stride):
            self.env.step(target)
        return self.state()

    def advance(self, action: np.ndarray) -> PushTState:
        """`step` without gym-pusht's reward and observation (its shapely coverage costs ~80 % of a step):
        the same PD control and physics, for planners that roll the simulator out many times."""
        from pymunk import Vec2d  # already imported with gym-pusht

        env = self.env
        target = np.clip(np.asarray(env.agent.position) + np.asarray(action, dtype=np.float64), 0, WORKSPACE)
        goal = Vec2d(*target)
        substeps = int(1 / (env.dt * env.control_hz))
        for _ in range(self.stride * substeps):
            env.agent.velocity += (env.k_p * (goal - env.agent.position) + env.k_v * (Vec2d(0, 0) - env.agent.velocity)
                                   ) * env.dt
            env.space.step(env.dt)
        return self.state()

    def render(self) -> np.ndarray:
        """Current frame (S, S, 3) uint8, the goal region drawn as gym-pusht draws it."""
        return self.env._render()
