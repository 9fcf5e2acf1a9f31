#!/usr/bin/env python
"""A diagnostic: CAPE's MPC with a checkpoint's dynamics head rolled out from the simulator's TRUE state (no
perception), on `cape eval mpc`'s goal episodes and schedule. Set beside `cape eval mpc` on the same seed, it
splits a closed-loop shortfall into the dynamics head and cost (this) and the state head's reading (the rest).

    python scripts/true-state-dynamics.py cape/assets/arm_demo.safetensors --env metaworld-push --seed 2 \\
        --episodes 50 --goal-steps 20 --horizon 10 --execute 2 --no-shrink
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cape.checkpoint import load_checkpoint
from cape.dynamics import StateDynamics
from cape.envs import Env, get_env
from cape.eval.episodes import make_episodes, step_budget
from cape.eval.mpc import evaluate
from cape.eval.policies import MPCOptions, RecedingCEM
from cape.plan.cem import CEMConfig, cem_loop


class TrueStateMPC(RecedingCEM):
    """CEM over raw actions, scored by the head's distance after rolling out from the true state."""

    def __init__(self, env: Env, head: StateDynamics, opts: MPCOptions, seed: int) -> None:
        super().__init__(opts, seed)
        self.env, self.head = env, head
        self.low, self.high = torch.tensor(env.spec.action_low), torch.tensor(env.spec.action_high)

    def plan(self, frame: np.ndarray, cfg: CEMConfig, seed: int,
             warm: torch.Tensor | None) -> tuple[np.ndarray, torch.Tensor]:
        start = torch.tensor(self.env.state().vector, dtype=torch.float32)[None]
        goal = torch.tensor(self.ep.goal.vector, dtype=torch.float32)
        mu = warm if warm is not None else torch.zeros(1, cfg.horizon, len(self.low))

        def costs(cand: torch.Tensor) -> torch.Tensor:  # (1, N, H, A) -> (1, N)
            with torch.no_grad():
                return self.head.distance(self.head.rollout(start, cand)[:, :, -1], goal)

        mean, _, _ = cem_loop(costs, mu, cfg, [seed], (self.low, self.high))
        return mean[0].clamp(self.low, self.high).numpy()[: cfg.steps or cfg.horizon], mean[0]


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
