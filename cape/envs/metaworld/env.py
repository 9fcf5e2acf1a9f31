"""Meta-World reach-v3 and push-v3 (the Sawyer arm, MuJoCo) as CAPE environments: `metaworld-reach`,
`metaworld-push` (also `cape data metaworld --task reach-v3 | push-v3`).

The simulator (`cape_sims.metaworld`, torch-free: the runner steps it too): 4-D actions in [-1,
1] (end-effector dx, dy, dz: 1 cm of the hand's mocap target per unit and env step; gripper effort, -1 open .. +1
closed), each held for `HOLD_STEPS` = 5 Meta-World env steps (80 Hz; a model step is 62.5 ms, 16 per second, and
moves the hand up to 5 cm per axis); frames from a fixed camera over the workspace; states are the full MuJoCo
state, recorded as (hand xyz, gripper, object xyz).

Success against a goal state: reach, the hand within `SUCCESS_HAND` = 5 cm of the goal's hand; push, the
puck within `SUCCESS_OBJECT` = 5 cm of the goal's puck (Meta-World's own radii, against its goal sites). The
"object-moving" episodes: the puck moves more than 5 cm from start to goal. Baselines: do nothing; drive
the hand straight to the goal's hand position (`StraightToGoal`), gripper effort 0.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from cape_sims.metaworld import (
    ACTION_NAMES,
    ACTION_SCALE,
    ENV_HZ,
    STATE_NAMES,
    MetaWorldSim,
    MetaWorldState,
    StateRecord,
    within,
)

if TYPE_CHECKING:
    from cape.envs.base import GoalEpisode

from cape.envs import register_env
from cape.envs.base import Baseline, DoNothing, EnvSpec, PlanningDefaults, Policy, Trajectory

__all__ = ["HAND_SHAPING", "HOLD_STEPS", "SPECS", "STEP_MOVE", "SUCCESS_HAND", "SUCCESS_OBJECT",
           "MetaWorldPush", "MetaWorldReach", "StraightToGoal", "hand_move"]

HOLD_STEPS = 5  # Meta-World env steps per model step: expert push solves in ~40 model steps (200 env steps)
SUCCESS_HAND = 0.05  # m: reach's success radius (Meta-World reach-v3: tcp within 5 cm of its goal)
SUCCESS_OBJECT = 0.05  # m: push's success radius (Meta-World push-v3: TARGET_RADIUS)
STEP_MOVE = 0.002  # m: a puck moving more than this in one model step is moving
HAND_SHAPING = 0.2  # push's oracle cost: weight of the hand-to-puck distance while the puck is off its goal
UNITS = ("end-effector move (dx, dy, dz: 1 cm per unit per env step, held for the hold steps) and gripper "
         "effort (-1 open .. +1 closed), each in [-1, 1]")


def _spec(task: str, headline: str, planning: PlanningDefaults) -> EnvSpec:
    return EnvSpec(title=f"Meta-World {task}", generator=f"cape.data.metaworld.{task}", state_names=STATE_NAMES,
                   action_names=ACTION_NAMES, action_units=UNITS, action_relative=True,
                   action_low=(-1.0,) * len(ACTION_NAMES), action_high=(1.0,) * len(ACTION_NAMES), sim_hz=ENV_HZ,
                   hold_steps=HOLD_STEPS, error_names=("hand_cm", "object_cm"), headline_error=headline,
                   agent_state=STATE_NAMES[:4],  # the hand and the gripper: what an arm dataset records
                   planning=planning)


# The arm report's settings (docs/arm.md, chosen on seed 2): reach goals 10 steps ahead, planned in the latent
# space (the state head reads reach frames less well); push goals 20 steps ahead, H 10, m 2, no shrink.
SPECS = {"reach-v3": _spec("reach-v3", "hand_cm", PlanningDefaults(goal_steps=10, space="latent")),
         "push-v3": _spec("push-v3", "object_cm", PlanningDefaults(goal_steps=20, horizon=10, execute=2,
                                                                    shrink=False))}


class _MetaWorld(MetaWorldSim):
    """A Meta-World task with the `cape.envs.Env` protocol; subclasses name the task."""

    task_name: str
    name: str
    spec: EnvSpec
    success_part: str  # what the success test measures: "hand" or "object" (MetaWorldState's property)
    success_radius: float  # m

    def __init__(self, image_size: int = 96, hold_steps: int | None = None) -> None:
        super().__init__(self.task_name, image_size, hold_steps or self.spec.hold_steps)

    def state_from(self, vector: np.ndarray) -> MetaWorldState:
        return MetaWorldState(np.asarray(vector, dtype=np.float64))  # `set_state` settles the arm to it

    def advance(self, action: np.ndarray) -> MetaWorldState:
        return self.step(action)

    def reached(self, state: MetaWorldState, goal: MetaWorldState) -> bool:
        return within(state, goal, self.success_part, self.success_radius)

    def goal_errors(self, state: MetaWorldState, goal: MetaWorldState) -> dict[str, float]:
        """The hand's and the puck's distances to the goal's, in cm."""
        return {"hand_cm": 100 * float(np.linalg.norm(state.hand - goal.hand)),
                "object_cm": 100 * float(np.linalg.norm(state.object - goal.object))}

    def objects_moved(self, start: MetaWorldState, goal: MetaWorldState) -> bool:
        return bool(np.linalg.norm(goal.object - start.object) > SUCCESS_OBJECT)

    def moving_steps(self, states: np.ndarray) -> np.ndarray:
        """The puck moves more than `STEP_MOVE` in the step."""
        return np.linalg.norm(np.diff(states[:, 4:7], axis=0), axis=1) > STEP_MOVE

    def scripted_episode(self, seed: np.random.SeedSequence | int, steps: int) -> Trajectory:
        from cape.envs.metaworld.scripted import MIXES, generate_episode

        return generate_episode(self, seed, steps, MIXES[self.task_name])

    def straight_line(self, start: MetaWorldState, goal: MetaWorldState, steps: int) -> np.ndarray:
        """(steps, 4) the hand's moves straight to the goal's hand, assuming the hand follows its target."""
        hand, moves = start.hand.copy(), []
        for _ in range(steps):
            moves.append(hand_move(hand, goal.hand, self.hold_steps))
            hand = hand + moves[-1][:3] * ACTION_SCALE * self.hold_steps
        return np.asarray(moves, dtype=np.float32)

    def baselines(self) -> dict[str, Policy]:
        return {"do_nothing": DoNothing(self), "straight_to_goal": StraightToGoal(self)}

    # --- the runner's episodes file (`cape.envs.RunnerExport`; clients/metaworld/run.py reads it) ------

    episodes_format = "cape.metaworld-episodes/1"

    def runner_protocol(self) -> dict[str, Any]:
        return {"env": f"Meta-World {self.task_name} (cape_sims.metaworld.MetaWorldSim)", "task": self.task_name,
                "success": {"part": self.success_part, "radius_m": self.success_radius,
                            "rule": f"|{self.success_part} - goal's| < radius_m at any model step within max_steps"}}

    def runner_episode(self, ep: GoalEpisode) -> dict[str, Any]:
        """The full MuJoCo states of start and goal: `MetaWorldSim.set_state` lands on them exactly."""
        return {"start": StateRecord.of(ep.start).model_dump(), "goal": StateRecord.of(ep.goal).model_dump()}


class MetaWorldReach(_MetaWorld):
    task_name, name, spec = "reach-v3", "metaworld-reach", SPECS["reach-v3"]
    success_part, success_radius = "hand", SUCCESS_HAND

    def goal_distance(self, state: MetaWorldState, goal: MetaWorldState) -> float:
        return float(np.linalg.norm(state.hand - goal.hand)) / SUCCESS_HAND


class MetaWorldPush(_MetaWorld):
    task_name, name, spec = "push-v3", "metaworld-push", SPECS["push-v3"]
    success_part, success_radius = "object", SUCCESS_OBJECT

    def goal_distance(self, state: MetaWorldState, goal: MetaWorldState) -> float:
        """The puck's distance / 5 cm, plus, while the puck is outside the success radius, `HAND_SHAPING` x
        the hand's distance to the puck / 5 cm: the puck's term alone is flat until the hand touches it, so a
        short-horizon search (the oracle) would never find the puck. Still < 1 exactly inside the region."""
        puck = float(np.linalg.norm(state.object - goal.object)) / SUCCESS_OBJECT
        if puck < 1.0:
            return puck
        return puck + HAND_SHAPING * float(np.linalg.norm(state.hand - state.object)) / SUCCESS_OBJECT


def hand_move(hand: np.ndarray, target: np.ndarray, hold_steps: int) -> np.ndarray:
    """(4,) the action that moves the hand's target the whole way to `target` in one model step, clipped to
    [-1, 1] (at most `hold_steps` cm per axis), gripper effort 0."""
    move = (np.asarray(target) - np.asarray(hand)) / (ACTION_SCALE * hold_steps)
    return np.append(np.clip(move, -1.0, 1.0), 0.0).astype(np.float32)


class StraightToGoal(Baseline):
    env: _MetaWorld

    def scripted(self, frame: np.ndarray, t: int) -> np.ndarray:
        return hand_move(self.env.state().hand, self.ep.goal.hand, self.env.hold_steps)[None]


for _cls in (MetaWorldReach, MetaWorldPush):
    register_env(_cls.name, _cls, f"generate Meta-World {_cls.task_name} trajectories (MuJoCo)", extras=("arm",),
                 bundled_model="arm", task=("metaworld", _cls.task_name))
