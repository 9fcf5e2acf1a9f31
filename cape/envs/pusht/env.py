"""PushT as a CAPE environment: gym-pusht (sims/cape_sims/pusht.py) with DINO-WM's protocol and its baselines.

Model actions are relative pusher moves in px of the 512 x 512 workspace, each held for 5 simulator steps
(10 Hz control: 2 model steps per second), within ±80 px per dimension (the data generator's range,
cape/envs/pusht/scripted.py). Success (DINO-WM's): the position error of agent and block together < 20 px and the
block's angle within pi/9. The "block-moving" episodes: the block moves > 20 px or turns > pi/9 from
start to goal.

Baselines, seeing the true state: do nothing; drive the pusher straight to the goal's pusher position
(`StraightToGoal`); the data generator's goal-directed push steered by the true block and goal poses
(`PrivilegedPusher`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from cape_sims.pusht import (
    ACTION_NAMES,
    ACTION_UNITS,
    GENERATOR,
    STATE_NAMES,
    SUCCESS_ANGLE,
    SUCCESS_POS,
    T_COM,
    WORKSPACE,
    PushTSim,
    PushTState,
    angle_diff,
    block_points,
    reached,
)

from cape.envs import register_env
from cape.envs.base import Baseline, DoNothing, EnvSpec, Policy, Trajectory
from cape.envs.pusht.scripted import MAX_MOVE, clipped_move, generate_episode

if TYPE_CHECKING:
    from cape.envs.base import GoalEpisode

__all__ = ["HOLD_STEPS", "SPEC", "PrivilegedPusher", "PushT", "StraightToGoal", "block_centre", "goal_distance",
           "goal_errors", "is_block_moving", "reset_to_state", "straight_line"]

HOLD_STEPS = 5  # simulator steps per model step (DINO-WM's frame stride)
STEP_MOVE_PX, STEP_TURN_RAD = 1.0, 0.02  # a block moving more than this in one model step is moving
RESET_TOLERANCE = 1e-9  # px / rad: how close gym-pusht's reset must land to an exported state

SPEC = EnvSpec(title="PushT", generator=GENERATOR, state_names=STATE_NAMES, action_names=ACTION_NAMES,
               action_units=ACTION_UNITS, action_relative=True, action_low=(-MAX_MOVE,) * len(ACTION_NAMES),
               action_high=(MAX_MOVE,) * len(ACTION_NAMES), sim_hz=10.0, hold_steps=HOLD_STEPS,
               error_names=("agent_px", "block_px", "angle_rad"), headline_error="block_px",
               agent_state=STATE_NAMES[:2],  # the pusher's xy: lerobot/pusht's observation.state
               action_scale=WORKSPACE)


class PushT(PushTSim):
    """gym-pusht at model-step granularity (`PushTSim`) with the `cape.envs.Env` protocol."""

    name = "pusht"
    spec = SPEC

    def __init__(self, image_size: int = 96, hold_steps: int | None = None) -> None:
        super().__init__(image_size=image_size, stride=hold_steps or SPEC.hold_steps)
        self.image_size, self.hold_steps = image_size, self.stride

    def state_from(self, vector: np.ndarray) -> PushTState:
        return PushTState(np.asarray(vector, dtype=np.float64))

    def reached(self, state: PushTState, goal: PushTState) -> bool:
        return reached(state, goal)

    def goal_errors(self, state: PushTState, goal: PushTState) -> dict[str, float]:
        return goal_errors(state, goal)

    def goal_distance(self, state: PushTState, goal: PushTState) -> float:
        return goal_distance(state, goal)

    def objects_moved(self, start: PushTState, goal: PushTState) -> bool:
        return is_block_moving(start, goal)

    def moving_steps(self, states: np.ndarray) -> np.ndarray:
        """The block moves > 1 px or turns > 0.02 rad in the step."""
        dpos = np.linalg.norm(np.diff(states[:, 2:4], axis=0), axis=1)
        dang = np.abs((np.diff(states[:, 4]) + np.pi) % (2 * np.pi) - np.pi)
        return (dpos > STEP_MOVE_PX) | (dang > STEP_TURN_RAD)

    def scripted_episode(self, seed: np.random.SeedSequence | int, steps: int) -> Trajectory:
        return generate_episode(seed, steps, self.stride, self.image_size, sim=self)

    def straight_line(self, start: PushTState, goal: PushTState, steps: int) -> np.ndarray:
        return straight_line(start, goal, steps)

    def baselines(self) -> dict[str, Policy]:
        return {"do_nothing": DoNothing(self), "straight_to_goal": StraightToGoal(self),
                "privileged_pusher": PrivilegedPusher(self)}

    # --- the runner's episodes file (`cape.envs.RunnerExport`; clients/pusht/run.py reads it) ---------

    episodes_format = "cape.pusht-episodes/1"

    def runner_protocol(self) -> dict[str, Any]:
        return {"env": "gym_pusht/PushT-v0",
                "success": {"position_px": SUCCESS_POS, "angle_rad": SUCCESS_ANGLE,
                            "rule": "|(agent xy, block xy) - goal| < position_px and block angle error < angle_rad "
                                    "at any model step within max_steps"}}

    def runner_episode(self, ep: GoalEpisode) -> dict[str, Any]:
        """The poses and the `reset_to_state` vectors landing on them: gym-pusht's public reset sets the
        block's position before its angle, which turns the block about its centre of mass, so a pose is not
        where that reset lands. With the vectors the runner needs neither the T's geometry nor gym-pusht's
        internals (each is checked here to `RESET_TOLERANCE`)."""
        out = {}
        for key, state in (("start", ep.start), ("goal", ep.goal)):
            out[key], out[f"{key}_reset"] = state.vector.tolist(), reset_to_state(state)
            self.check_reset(out[f"{key}_reset"], out[key])
        return out

    def check_reset(self, vector: list[float], state: list[float]) -> None:
        """Reset gym-pusht through its public option and check where it lands (pose as `state()`)."""
        self.env.reset(options={"reset_to_state": vector})
        error = float(np.abs(self.state().vector - np.asarray(state)).max())
        if error > RESET_TOLERANCE:
            raise RuntimeError(f"gym-pusht's reset_to_state {vector} lands {error:.3g} away from {state}: has its "
                               "reset order changed? (see cape/envs/pusht/env.py)")


def goal_errors(state: PushTState, goal: PushTState) -> dict[str, float]:
    """Pusher and block position errors (px) and the block's angle error (rad) of `state` against `goal`."""
    return {"agent_px": float(np.linalg.norm(state.agent - goal.agent)),
            "block_px": float(np.linalg.norm(state.block - goal.block)),
            "angle_rad": angle_diff(state.angle, goal.angle)}


def goal_distance(state: PushTState, goal: PushTState) -> float:
    """The success test's terms as one cost: position error / 20 px + angle error / (pi/9); < 1 is inside."""
    pos = float(np.linalg.norm(np.concatenate([state.agent - goal.agent, state.block - goal.block])))
    return pos / SUCCESS_POS + angle_diff(state.angle, goal.angle) / SUCCESS_ANGLE


def is_block_moving(start: PushTState, goal: PushTState) -> bool:
    return bool(np.linalg.norm(goal.block - start.block) > SUCCESS_POS
                or angle_diff(goal.angle, start.angle) > SUCCESS_ANGLE)


def straight_line(start: PushTState, goal: PushTState, steps: int) -> np.ndarray:
    """(steps, 2) the straight-to-goal baseline's moves (`clipped_move`), played open loop from `start`."""
    agent, moves = start.agent.copy(), []
    for _ in range(steps):
        move = clipped_move(agent, goal.agent)
        moves.append(move)
        agent = agent + move
    return np.asarray(moves, dtype=np.float32)


class StraightToGoal(Baseline):
    env: PushT

    def scripted(self, frame: np.ndarray, t: int) -> np.ndarray:
        return clipped_move(self.env.state().agent, self.ep.goal.agent)[None].astype(np.float32)


class PrivilegedPusher(Baseline):
    """The generator's goal-directed push (cape/envs/pusht/scripted.py), closed loop on the true poses: get behind the
    block's centre of mass on the line to the goal's, going round the block rather than through it, push
    along that line, then drive the pusher to the goal's pusher position. Like the generator, it does not
    steer the angle."""

    env: PushT
    standoff = 95.0  # px behind the centre of mass: just outside the T (its far points are ~75 px out)
    clearance = 85.0  # px: a path passing closer than this to the centre of mass goes round
    near = 8.0  # px: block close enough, go for the pusher's goal
    speed = 40.0  # px per model step while pushing, inside the generator's 15-50

    def scripted(self, frame: np.ndarray, t: int) -> np.ndarray:
        s, g = self.env.state(), self.ep.goal
        com, goal_com = block_centre(s), block_centre(g)
        delta = goal_com - com
        dist = float(np.linalg.norm(delta))
        if dist < self.near:
            return clipped_move(s.agent, g.agent)[None].astype(np.float32)
        direction = delta / dist
        contact = com - self.standoff * direction
        rel = com - s.agent
        along, across = float(np.dot(rel, direction)), abs(float(rel[0] * direction[1] - rel[1] * direction[0]))
        if across < 20.0 and 0.0 < along < self.standoff + 10.0:  # behind the block, on the line: push
            return (min(self.speed, dist) * direction)[None].astype(np.float32)
        return clipped_move(s.agent, self._waypoint(s.agent, com, contact))[None].astype(np.float32)

    def _waypoint(self, agent: np.ndarray, com: np.ndarray, contact: np.ndarray) -> np.ndarray:
        """`contact`, or, when the straight path would hit the block, a point up to 60° further round a
        circle about the block, towards the contact's side."""
        seg = contact - agent
        u = float(np.clip(np.dot(com - agent, seg) / max(float(np.dot(seg, seg)), 1e-9), 0.0, 1.0))
        if np.linalg.norm(agent + u * seg - com) >= self.clearance:
            return contact
        here = np.arctan2(*(agent - com)[::-1])
        there = np.arctan2(*(contact - com)[::-1])
        turn = float(np.clip((there - here + np.pi) % (2 * np.pi) - np.pi, -np.pi / 3, np.pi / 3))
        return com + 1.1 * self.standoff * np.array([np.cos(here + turn), np.sin(here + turn)])


def reset_to_state(state: PushTState) -> list[float]:
    """The `reset_to_state` that lands gym-pusht on `state`: the block position shifted so that turning it
    about its centre of mass (T_COM in the block's frame) afterwards brings its origin to `state.block`."""
    com = np.asarray([T_COM])
    block = block_points(state.block[None] - com, np.array([state.angle]), com)[0, 0]
    return [*state.agent.tolist(), *block.tolist(), state.angle]


def block_centre(state: PushTState) -> np.ndarray:
    """The block's centre of mass in workspace px (its pose is the T's origin, on the bar's top edge)."""
    return block_points(state.block[None], np.array([state.angle]), np.array([T_COM]))[0, 0]


register_env("pusht", PushT, "generate PushT trajectories with the gym-pusht simulator", extras=("sim",),
             bundled_model="pusht")
