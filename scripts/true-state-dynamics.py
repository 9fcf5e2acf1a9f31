#!/usr/bin/env python
"""A diagnostic: CAPE's MPC with a checkpoint's dynamics head rolled out from the simulator's TRUE state (no
perception), on `cape eval mpc`'s goal episodes and schedule. Set beside `cape eval mpc` on the same seed, it
splits a closed-loop shortfall into the dynamics head and cost (this) and the state head's reading (the rest).

    python scripts/true-state-dynamics.py cape/assets/arm_demo.safetensors --env metaworld-push --seed 2 \\
        --episodes 50 --goal-steps 20 --horizon 10 --execute 2 --no-shrink
"""

from __future__ import annotations

import argparse
from typing import Any

import torch

from cape.checkpoint import load_checkpoint
from cape.dynamics import StateDynamics
from cape.envs import Env, get_env
from cape.eval.episodes import make_episodes, step_budget
from cape.eval.mpc import evaluate
from cape.eval.policies import MPCOptions, OracleMPC
from cape.plan.cem import COST_MODES, CEMConfig


class TrueStateMPC(OracleMPC):
    """The oracle's CEM over raw actions (scale 1), scored by the head's rollout from the true state instead of
    the simulator's."""

    def __init__(self, env: Env, head: StateDynamics, opts: MPCOptions, seed: int) -> None:
        super().__init__(env, env, opts, seed, scale=1.0)
        self.head = head

    def _costs(self, start: Any, cand: torch.Tensor, cfg: CEMConfig) -> torch.Tensor:
        """cand (1, N, H, A) raw -> (1, N) the head's distance to the goal, reduced by the cost mode."""
        state = torch.tensor(start.vector, dtype=torch.float32)[None]
        goal = torch.tensor(self.ep.goal.vector, dtype=torch.float32)
        with torch.no_grad():
            return COST_MODES[cfg.cost].reduce(self.head.distance(self.head.rollout(state, cand), goal))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--env", default="metaworld-push")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--goal-steps", type=int, default=20)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--execute", type=int, default=5)
    p.add_argument("--shrink", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--init-std", type=float, default=0.5, help="CEM's sigma^0 in raw action units")
    args = p.parse_args()
    torch.set_num_threads(1)
    model = load_checkpoint(args.checkpoint)
    env = get_env(args.env)(model.config.image_size)
    episodes = make_episodes(env, args.seed, args.episodes, args.goal_steps)
    opts = MPCOptions(horizon=args.horizon, execute=args.execute, shrink=args.shrink, init_std=args.init_std,
                      goal_steps=args.goal_steps, space="dynamics")
    result = evaluate(env, episodes, TrueStateMPC(env, model.dynamics.eval(), opts, args.seed), "true state",
                      step_budget(args.goal_steps))
    moving = [e.block_moving for e in episodes]
    print(f"{opts.label()}: {result.rate():.1f} % of {len(episodes)}, object-moving {result.rate(moving):.1f} % "
          f"(n = {sum(moving)}), their final errors {result.median_errors(moving)}")


if __name__ == "__main__":
    main()
