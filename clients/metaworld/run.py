"""Play Meta-World reach/push closed loop through a running CAPE server, with only cape_client, cape_sims, Meta-World.

    pip install ./clients/python './sims[metaworld]'  # cape-client, cape-sims and metaworld 3.1.1: no torch, no cape
    python clients/metaworld/run.py --url http://127.0.0.1:8000 --model arm --episodes 10 --gif episode.gif
    python clients/metaworld/run.py --episodes-file clients/metaworld/episodes_reach_seed1.json

The model plans RELATIVE end-effector moves (dx, dy, dz) and a gripper effort, each in [-1, 1]. One model step
holds the action for the contract's hold steps (5 Meta-World env steps: 62.5 ms, up to 5 cm per axis), and the
frames come from the fixed camera the model was trained with: both are `cape_sims.metaworld.MetaWorldSim`,
the very simulator wrapper `cape data` and `cape eval mpc` use, so the runner sees the training frames.

    sim = MetaWorldSim("push-v3", image_size=96, hold_steps=5)
    sim.set_state(episode.start.state())              # the exact MuJoCo state of the episode's start
    frame = sim.render()                              # (96, 96, 3) uint8
    sim.step(plan.actions[0])                         # (4,): dx, dy, dz, gripper

The episodes are `cape eval mpc --env metaworld-push --goal-steps 20 --seed 1`'s held-out goals, exported by
`cape eval episodes` into episodes_push_seed1.json beside this file (episodes_reach_seed1.json: reach, 10 steps
ahead; `--episodes-file` for others): full MuJoCo states, so the start and the goal land exactly. The rest is
`cape eval mpc`'s protocol through `cape_client.runner` (shared with clients/pusht/run.py): its success test,
receding-horizon schedule, per-step planner seeds and warm starts. With the same checkpoint the per-episode
outcomes match `cape eval mpc`'s (tests/clients/test_metaworld.py checks it).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

import numpy as np
from cape_client.runner import Contract, EpisodeProtocol, EpisodeRecord, load_episodes, parse_args, run
from cape_sims.metaworld import ACTION_NAMES, MetaWorldSim, MetaWorldState, StateRecord, within
from pydantic import BaseModel, Field

EPISODES_FILE = Path(__file__).with_name("episodes_push_seed1.json")
MODEL = "arm"  # the bundled arm model's name on a server of several (GET /v1/models)


# --- the episodes file (`cape eval episodes --env metaworld-*` writes it) -------------------------------


class Success(BaseModel):
    part: Literal["hand", "object"]  # what must be near the goal's: the hand (reach) or the puck (push)
    radius_m: float = Field(gt=0)


class ArmProtocol(EpisodeProtocol):
    task: str
    hold_steps: int = Field(ge=1)
    success: Success


class Episode(EpisodeRecord):
    start: StateRecord
    goal: StateRecord


class EpisodesFile(BaseModel):
    format: Literal["cape.metaworld-episodes/1"]  # what `cape eval episodes` writes
    protocol: ArmProtocol
    episodes: list[Episode] = Field(min_length=1)


def reached(state: MetaWorldState, goal: MetaWorldState, success: Success) -> bool:
    """cape eval mpc's success test (`within`, the environments' own), on the rule the file names."""
    return within(state, goal, success.part, success.radius_m)


# --- the simulator --------------------------------------------------------------------------------------


class ArmWorld:
    """`cape_client.episode.World` on Meta-World: exact resets to the file's states, one model step per action."""

    def __init__(self, contract: Contract, protocol: ArmProtocol) -> None:
        if contract.hold_steps != protocol.hold_steps or len(contract.low) != len(ACTION_NAMES):
            raise SystemExit(f"the server's model holds {len(contract.low)}-D actions for {contract.hold_steps} steps; "
                             f"these episodes need {len(ACTION_NAMES)}-D ({', '.join(ACTION_NAMES)}) held "
                             f"{protocol.hold_steps}: pick the arm model (--model)")
        self.sim = MetaWorldSim(protocol.task, image_size=contract.frame, hold_steps=contract.hold_steps)
        self.success = protocol.success

    def goal_frame(self, ep: Episode) -> np.ndarray:
        self.sim.set_state(ep.goal.state())
        return self.sim.render()

    def start(self, ep: Episode) -> tuple[np.ndarray, bool]:
        self.goal = ep.goal.state()
        state = self.sim.set_state(ep.start.state())
        return self.sim.render(), reached(state, self.goal, self.success)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        state = self.sim.step(action)
        return self.sim.render(), reached(state, self.goal, self.success)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv, __doc__.split("\n\n")[0], EPISODES_FILE, model=MODEL)
    data = load_episodes(EpisodesFile, args.episodes_file, args.episodes)
    return run(args, data, lambda contract: ArmWorld(contract, data.protocol))


if __name__ == "__main__":
    sys.exit(main())
