"""Issue 24: variants of the inverse planner on one model and one set of goals, paired (not adopted; the figures
are in docs/evaluation.md). Each variant plays the same block-moving goals of `--seed` as `cape eval mpc
--moving-only --planner inverse` does, and the script prints its success and McNemar's p against the default.

    PYTHONPATH=. python scripts/inverse-variants.py runs/s15/run8_inv.safetensors --seed 2 --episodes 100

- `floor2`, `floor3`: the proposal's h at least 2 or 3 once the goal's steps are spent (the default: 1);
- `execute5`: the schedule's m = 5 actions of each proposal executed before the next (the default: 1);
- `cem1`, `cem05`: CEM in the latent space started from the proposal (sigma^0 1.0 or 0.5), m = 5.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from cape.checkpoint import load_model
from cape.eval.episodes import moving_episodes, step_budget
from cape.eval.mpc import MethodResult, evaluate
from cape.eval.policies import InversePolicy, LocalPolicy, MPCOptions, spec_bounds
from cape.eval.sources import env_for
from cape.eval.stats import mcnemar_p
from cape.plan.cem import plan


class Floor(InversePolicy):
    """The proposal's h never below `floor`."""

    def __init__(self, *args: object, floor: int, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.floor = floor

    def act(self, frame: np.ndarray, t: int, prefix: np.ndarray | None = None) -> np.ndarray:
        opts = self.opts
        self.opts = dataclasses.replace(opts, goal_steps=max(opts.goal_steps, t + self.floor))
        try:
            return super().act(frame, t, prefix)
        finally:
            self.opts = opts


class SeededCEM(LocalPolicy):
    """CEM whose first mean is the inverse head's proposal for the plan's horizon."""

    def reset(self, ep: object, goal: np.ndarray) -> None:
        super().reset(ep, goal)  # type: ignore[arg-type]
        with torch.no_grad():
            self.goal_state = self.model.plan_state(self.model.context(torch.from_numpy(goal[None])))

    def plan(self, frame, cfg, seed, warm, prefix=None):
        with torch.no_grad():
            ctx = self.model.context(torch.from_numpy(frame[None]))
            h = torch.full((1,), cfg.horizon, dtype=torch.long)
            mu = self.model.propose(self.model.plan_state(ctx), self.goal_state, h)[:, :cfg.horizon]
        actions, info = plan(self.model, ctx, self.goal, cfg, bounds=self.bounds, seeds=[seed], warm_start=mu)
        return actions[0].numpy(), info.mean[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--variants", nargs="+", default=["floor2", "floor3", "execute5", "cem1", "cem05"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    model = load_model(args.checkpoint, args.threads)
    env = env_for(model, "pusht")
    episodes, bounds = moving_episodes(env, args.seed, args.episodes), spec_bounds(env.spec)
    inverse = MPCOptions(planner="inverse", execute=1)
    policies = {"default": InversePolicy(model, inverse, args.seed, bounds),
                "floor2": Floor(model, inverse, args.seed, bounds, floor=2),
                "floor3": Floor(model, inverse, args.seed, bounds, floor=3),
                "execute5": InversePolicy(model, dataclasses.replace(inverse, execute=5), args.seed, bounds),
                "cem1": SeededCEM(model, MPCOptions(), args.seed, bounds),
                "cem05": SeededCEM(model, MPCOptions(init_std=0.5), args.seed, bounds)}
    runs: dict[str, MethodResult] = {}
    for name in ["default", *args.variants]:
        runs[name] = evaluate(env, episodes, policies[name], name, step_budget(MPCOptions().goal_steps))
    base = [r.success for r in runs["default"].results]
    out = {}
    for name, run in runs.items():
        these = [r.success for r in run.results]
        out[name] = {"success_rate": run.rate(), "mcnemar_p_vs_default": mcnemar_p(these, base), "per_episode": these}
        print(f"{name:>9}: {run.rate():5.1f} %  McNemar p vs default = {out[name]['mcnemar_p_vs_default']:.3g}")
    if args.json:
        args.json.write_text(json.dumps({"checkpoint": str(args.checkpoint), "seed": args.seed, **out}, indent=1))


if __name__ == "__main__":
    main()
