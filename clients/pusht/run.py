"""Play gym-pusht closed loop through a running CAPE server, with only `cape_client` and gym-pusht.

    pip install ./clients/python gym-pusht            # nothing else: no torch, no cape
    python clients/pusht/run.py --url http://127.0.0.1:8000 --episodes 10 --gif episode.gif

The model plans RELATIVE pusher moves (px); gym-pusht's `env.step` takes an ABSOLUTE target in [0, 512]^2,
and each of the model's steps is 5 simulator steps. So one model step is (`hold` below):

    target = np.clip(obs["agent_pos"] + move, env.action_space.low, env.action_space.high)
    for _ in range(hold_steps):                      # 5 for PushT
        obs, _, _, _, info = env.step(target)

The facts come from the server (`client.info().action_contract`: hold_steps, low/high bounds, units,
relative); a server that reports none gets PushT's (5 steps, +-80 px, 96 px frames).

The episodes are `cape eval mpc --seed 1`'s held-out goals, exported by `cape eval episodes` into
episodes_seed1.json beside this file (`--episodes-file` for others). Everything else is `cape eval mpc`'s
protocol: its success test (`reached`), receding-horizon schedule and per-step planner seeds (`plan_schedule`,
`plan_seed` and `success_rate` from cape_client.mpc: the very functions cape eval mpc uses) and warm starts.
With the same checkpoint, the per-episode outcomes match `cape eval mpc`'s (tests/clients/test_pusht.py
checks it). The loop is `cape_client.episode.play_episode`, the one `cape eval mpc` plays; the HTTP planner and the
output are `cape_client.runner`'s, shared with the arm's runner.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Literal

import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0 with gymnasium)
import gymnasium as gym
import numpy as np
from cape_client.runner import Contract, EpisodeProtocol, EpisodeRecord, load_episodes, parse_args, run
from pydantic import BaseModel, Field

EPISODES_FILE = Path(__file__).with_name("episodes_seed1.json")
State = list[float]  # gym-pusht's pose: agent x, y, block x, y, angle
PUSHT = Contract(hold_steps=5, low=(-80.0, -80.0), high=(80.0, 80.0), frame=96, units="px")  # when unreported


# --- the episodes file (`cape eval episodes` writes it) -----------------------------------------------


class Success(BaseModel):
    position_px: float = Field(gt=0)
    angle_rad: float = Field(gt=0)


class PushTProtocol(EpisodeProtocol):
    success: Success


class Episode(EpisodeRecord):
    goal: State = Field(min_length=5, max_length=5, description="the goal pose (the success test's)")
    start_reset: State = Field(min_length=5, max_length=5, description="reset_to_state landing on the start")
    goal_reset: State = Field(min_length=5, max_length=5, description="reset_to_state landing on the goal")


class EpisodesFile(BaseModel):
    format: Literal["cape.pusht-episodes/1"]  # what `cape eval episodes` writes
    protocol: PushTProtocol
    episodes: list[Episode] = Field(min_length=1)


# --- the simulator: gym-pusht's public API only --------------------------------------------------------


def make_env(frame: int) -> gym.Env:
    return gym.make("gym_pusht/PushT-v0", obs_type="pixels_agent_pos", render_mode="rgb_array",
                    observation_width=frame, observation_height=frame)


def hold(env: gym.Env, obs: dict[str, Any], move: np.ndarray, hold_steps: int) -> tuple[dict[str, Any], dict]:
    """One model step: the plan's relative move -> gym-pusht's absolute target, clipped to the table, held."""
    target = np.clip(obs["agent_pos"] + move, env.action_space.low, env.action_space.high)
    for _ in range(hold_steps):
        obs, _, _, _, info = env.step(target)
    return obs, info


def reached(info: dict[str, Any], goal: State, success: Success) -> bool:
    """cape eval mpc's success test: |(agent xy, block xy) - goal's| < 20 px and block angle within pi/9."""
    pose = np.concatenate([info["pos_agent"], info["block_pose"][:2]])
    angle = abs((info["block_pose"][2] - goal[4] + np.pi) % (2 * np.pi) - np.pi)
    return bool(np.linalg.norm(pose - np.asarray(goal[:4])) < success.position_px and angle < success.angle_rad)


class PushTWorld:
    """`cape_client.episode.World` on gym-pusht: resets to the file's states, holds each move."""

    def __init__(self, contract: Contract, success: Success) -> None:
        if len(contract.low) != 2:
            raise SystemExit(f"the server's model plans {len(contract.low)}-D actions; gym-pusht takes 2-D pusher "
                             "moves: pick the PushT model (--model)")
        self.env, self.contract, self.success = make_env(contract.frame), contract, success

    def goal_frame(self, ep: Episode) -> np.ndarray:
        obs, _ = self.env.reset(options={"reset_to_state": ep.goal_reset})
        return obs["pixels"]

    def start(self, ep: Episode) -> tuple[np.ndarray, bool]:
        self.obs, info = self.env.reset(options={"reset_to_state": ep.start_reset})
        self.goal = ep.goal
        return self.obs["pixels"], reached(info, ep.goal, self.success)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        self.obs, info = hold(self.env, self.obs, action, self.contract.hold_steps)
        return self.obs["pixels"], reached(info, self.goal, self.success)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv, __doc__.split("\n\n")[0], EPISODES_FILE)
    data = load_episodes(EpisodesFile, args.episodes_file, args.episodes)
    return run(args, data, lambda contract: PushTWorld(contract, data.protocol.success), fallback=PUSHT)


if __name__ == "__main__":
    sys.exit(main())
