"""The real Meta-World (v3, MuJoCo) simulator, wrapped at CAPE's model-step granularity.

One model step = the 4-D action (end-effector dx, dy, dz, gripper effort, each in [-1, 1]) held for
`hold_steps` Meta-World env steps. An env step is Meta-World's own (`frame_skip` = 5 MuJoCo steps of 2.5 ms,
80 Hz) and moves the hand's mocap target by `action * 1 cm`, so a model step of the default 5 env steps
(62.5 ms, 16 Hz) moves it by up to 5 cm per axis. The gripper effort is absolute (-1 open, +1 closed).

A state is the full MuJoCo integration state (`mj_getState(mjSTATE_INTEGRATION)`: qpos, qvel, mocap pose,
controls, warm start) plus the task's object and goal positions (`obj_init_pos`, `_target_pos`), so
`set_state` then the same actions reproduce the frames and states exactly. Its `vector` is what datasets
record: `STATE_NAMES` (hand xyz in m, gripper opening in [0, 1], object xyz in m).

Frames come from a fixed camera of its own (`CAMERA_LOOKAT` and the angles below), without shadows or
multisampling (llvmpipe renders a 96 px frame in ~15-25 ms instead of ~130 ms with the model's 4096 px
shadow map). The puck is drawn yellow (it is red like the arm otherwise) and
Meta-World's own goal marker is hidden: a CAPE goal is an image, the marker would be a second goal.
"""

from __future__ import annotations

import atexit
import os
import sys
import warnings
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

__all__ = ["ACTION_NAMES", "ACTION_SCALE", "CAMERA_LOOKAT", "ENV_HZ", "STATE_NAMES", "TASKS", "MetaWorldSim",
           "MetaWorldState", "StateRecord", "TaskInfo", "within"]

ACTION_NAMES = ("dx", "dy", "dz", "gripper")
ACTION_SCALE = 0.01  # m of mocap motion per unit action per env step (Meta-World's `action_scale`)
ENV_HZ = 80.0  # Meta-World env steps per second (5 MuJoCo steps of 2.5 ms)
STATE_NAMES = ("hand_x", "hand_y", "hand_z", "gripper", "object_x", "object_y", "object_z")
# The fixed camera: from the table's +x side, 1.3 m from the middle of the workspace and 40 degrees above
# it, 45 degree field of view: the hand's and the puck's whole ranges in view, the puck ~6 px wide at 96 px
# (Meta-World's corner cameras show the whole room, the puck at ~2 px, and are mounted upside down).
CAMERA_LOOKAT = (0.0, 0.7, 0.05)  # m
CAMERA_DISTANCE, CAMERA_AZIMUTH, CAMERA_ELEVATION = 1.31, 180.0, -40.4  # m, degrees
PUCK_RGBA = (1.0, 0.85, 0.1, 1.0)
HAND_START_LOW, HAND_START_HIGH = (-0.15, 0.5, 0.12), (0.15, 0.75, 0.25)  # m: above the puck's top
MIN_GOAL_DIST = 0.15  # m: Meta-World's own rejection of goals too close to the object (its reset loops on it)


@dataclass(frozen=True)
class TaskInfo:
    env_class: str  # metaworld.envs class
    policy_class: str  # metaworld.policies class: the shipped expert


TASKS = {"reach-v3": TaskInfo("SawyerReachEnvV3", "SawyerReachV3Policy"),
         "push-v3": TaskInfo("SawyerPushEnvV3", "SawyerPushV3Policy")}


@dataclass(frozen=True, eq=False)
class MetaWorldState:
    """The task-level vector (`STATE_NAMES`) and, when known, the full simulator state that produced it."""

    vector: np.ndarray  # (7,) float64
    physics: np.ndarray | None = field(default=None, repr=False)  # mjSTATE_INTEGRATION; None: vector only
    target: np.ndarray | None = None  # (3,) Meta-World's goal position (`_target_pos`: the expert's goal)
    obj_init: np.ndarray | None = None  # (3,) Meta-World's `obj_init_pos`

    @property
    def hand(self) -> np.ndarray:
        return self.vector[:3]

    @property
    def gripper(self) -> float:
        return float(self.vector[3])

    @property
    def object(self) -> np.ndarray:
        return self.vector[4:7]


def within(state: MetaWorldState, goal: MetaWorldState, part: str, radius: float) -> bool:
    """The arm's success test: `part` ("hand" or "object") of `state` within `radius` m of the goal's (the
    environments' `reached`, and the runner's on the rule its episodes file names)."""
    return bool(np.linalg.norm(getattr(state, part) - getattr(goal, part)) < radius)


class StateRecord(BaseModel):
    """A `MetaWorldState` as JSON (`cape eval episodes --env metaworld-*` writes them; the arm's runner reads
    them): float64 values survive the round trip exactly (JSON floats are shortest-repr doubles)."""

    vector: list[float] = Field(min_length=len(STATE_NAMES), max_length=len(STATE_NAMES))
    physics: list[float] = Field(min_length=1, description="mj_getState(mjSTATE_INTEGRATION) of the task's model")
    target: list[float] = Field(min_length=3, max_length=3)
    obj_init: list[float] = Field(min_length=3, max_length=3)

    @classmethod
    def of(cls, state: MetaWorldState) -> StateRecord:
        if state.physics is None or state.target is None or state.obj_init is None:
            raise ValueError("a state record needs the full simulator state (MetaWorldSim.state()), not a bare vector")
        return cls(vector=state.vector.tolist(), physics=state.physics.tolist(), target=state.target.tolist(),
                   obj_init=state.obj_init.tolist())

    def state(self) -> MetaWorldState:
        return MetaWorldState(np.asarray(self.vector), np.asarray(self.physics), np.asarray(self.target),
                              np.asarray(self.obj_init))


if "mujoco" not in sys.modules:  # mujoco reads it once, on import: headless EGL unless the user chose a backend
    os.environ.setdefault("MUJOCO_GL", "egl")


def _import_metaworld() -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium/metaworld import-time deprecation notes
        import metaworld.envs
        import metaworld.policies
    return metaworld


class MetaWorldSim:
    """A Meta-World v3 task (`TASKS`) at model-step granularity: `reset`, `set_state`, `step`, `render`."""

    def __init__(self, task: str, image_size: int = 96, hold_steps: int = 5) -> None:
        if task not in TASKS:
            raise ValueError(f"task {task!r}: choose from {sorted(TASKS)}")
        if image_size < 8 or hold_steps < 1:
            raise ValueError(f"image_size={image_size} must be >= 8 and hold_steps={hold_steps} >= 1")
        mw = _import_metaworld()  # first: it picks the GL backend before mujoco is imported
        import mujoco

        self.task, self.image_size, self.hold_steps = task, image_size, hold_steps
        self.env = getattr(mw.envs, TASKS[task].env_class)()  # no render_mode: this class owns the renderer
        self.env._set_task_called = True  # we draw the random positions ourselves (`reset`)
        self.env._freeze_rand_vec = True
        self.expert = getattr(mw.policies, TASKS[task].policy_class)()
        self._mj = mujoco
        self._style()
        self._renderer: Any = None
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._physics = np.empty(mujoco.mj_stateSize(self.env.model, self._spec))

    def _style(self) -> None:
        model = self.env.model
        puck = model.geom("objGeom").id
        model.geom_matid[puck], model.geom_rgba[puck] = -1, PUCK_RGBA
        model.site_rgba[model.site("goal").id, 3] = 0.0
        model.vis.quality.offsamples = 0

    # --- state -------------------------------------------------------------------------------------

    def reset(self, rng: np.random.Generator) -> MetaWorldState:
        """A random start from `rng`: Meta-World's object and goal ranges, the hand at a random height above."""
        space = self.env._random_reset_space
        vec = rng.uniform(space.low, space.high)
        while np.linalg.norm(vec[:2] - vec[3:5]) < MIN_GOAL_DIST:
            vec = rng.uniform(space.low, space.high)
        self.env._last_rand_vec = vec
        self.env.hand_init_pos = rng.uniform(HAND_START_LOW, HAND_START_HIGH)
        self.env.reset()
        self._mj.mj_forward(self.env.model, self.env.data)
        return self.state()

    def state(self) -> MetaWorldState:
        env = self.env
        self._mj.mj_getState(env.model, env.data, self._physics, self._spec)
        return MetaWorldState(self.vector(), self._physics.copy(), np.array(env._target_pos, dtype=np.float64),
                              np.array(env.obj_init_pos, dtype=np.float64))

    def vector(self) -> np.ndarray:
        env = self.env
        fingers = np.linalg.norm(env.data.body("rightclaw").xpos - env.data.body("leftclaw").xpos)
        return np.concatenate([env.get_endeff_pos(), [np.clip(fingers / 0.1, 0.0, 1.0)],  # Meta-World's obs[3]
                               env.get_body_com("obj")]).astype(np.float64)

    def set_state(self, state: MetaWorldState) -> MetaWorldState:
        """Place the simulator exactly at `state` (a state from `state()`), or, for a bare vector, settle the
        hand at its position and put the object at its position (approximate: the arm's joints are not in it)."""
        env = self.env
        if state.physics is None:
            return self._settle(state.vector)
        if state.physics.shape != self._physics.shape:
            raise ValueError(f"a {self.task} state has {self._physics.size} physics values, got {state.physics.size}: "
                             "a state recorded with another task or MuJoCo version")
        self._mj.mj_setState(env.model, env.data, state.physics, self._spec)
        env._target_pos, env.obj_init_pos = state.target.copy(), state.obj_init.copy()
        env.model.site("goal").pos = env._target_pos
        self._mj.mj_forward(env.model, env.data)  # positions for `vector` and the renderer
        # mj_forward's constraint solver rewrites the warm start: put the recorded one back, or the next step
        # differs from the recorded one in the last bits
        self._mj.mj_setState(env.model, env.data, state.physics, self._spec)
        return self.state()

    def _settle(self, vector: np.ndarray) -> MetaWorldState:
        env = self.env
        env.hand_init_pos = vector[:3].copy()
        env._reset_hand()  # 50 env steps with the mocap held at the hand position
        env._set_obj_xyz(vector[4:7])
        for _ in range(10):  # close the gripper to the recorded opening (-1 open ... +1 closed)
            env.do_simulation([1 - 2 * vector[3], 2 * vector[3] - 1], env.frame_skip)
        self._mj.mj_forward(env.model, env.data)
        return self.state()

    # --- dynamics and frames -----------------------------------------------------------------------

    def step(self, action: np.ndarray) -> MetaWorldState:
        """One model step: `action` (4,) clipped to [-1, 1], held for `hold_steps` env steps."""
        env, a = self.env, np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        for _ in range(self.hold_steps):
            env.set_xyz_action(a[:3])
            env.do_simulation([a[3], -a[3]], env.frame_skip)
        self._mj.mj_forward(env.model, env.data)
        return self.state()

    def expert_action(self) -> np.ndarray:
        """The shipped expert's action (4,) towards Meta-World's goal (`_target_pos`), from the true state."""
        v, env = self.vector(), self.env
        obs = np.concatenate([v[:3], v[3:4], v[4:7], np.zeros(4), env._target_pos])  # the fields it parses
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips, so do we
            return np.clip(self.expert.get_action(obs), -1.0, 1.0).astype(np.float64)

    def render(self) -> np.ndarray:
        """The current frame (image_size, image_size, 3) uint8 from the fixed camera."""
        if self._renderer is None:
            self._open_renderer()
        self._renderer.update_scene(self.env.data, camera=self._camera)
        self._renderer.scene.flags[self._mj.mjtRndFlag.mjRND_SHADOW] = 0
        return self._renderer.render()

    def _open_renderer(self) -> None:
        self._renderer = self._mj.Renderer(self.env.model, self.image_size, self.image_size)
        self._camera = self._mj.MjvCamera()
        self._camera.type = self._mj.mjtCamera.mjCAMERA_FREE
        self._camera.lookat[:] = CAMERA_LOOKAT
        self._camera.distance, self._camera.azimuth = CAMERA_DISTANCE, CAMERA_AZIMUTH
        self._camera.elevation = CAMERA_ELEVATION
        if not _OPEN:  # registered after mujoco's EGL teardown, so it runs before it (atexit is LIFO)
            atexit.register(_close_all)
        _OPEN.add(self)

    def close(self) -> None:
        """Free the GL context (also done at exit: mujoco's EGL finalisers would print tracebacks after it)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        _OPEN.discard(self)


# Simulators holding a GL context. One collected while the interpreter runs frees its context itself
# (mujoco's Renderer.__del__); the ones still alive at exit are closed by `_close_all`.
_OPEN: weakref.WeakSet[MetaWorldSim] = weakref.WeakSet()


def _close_all() -> None:
    for sim in list(_OPEN):
        sim.close()
