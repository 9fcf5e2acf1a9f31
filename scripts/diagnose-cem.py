"""Does CEM exploit the model, or is the model's prediction the limit? (issue 11 diagnostic)

For the block-moving held-out goals of a seed: CEM plans H = 5 actions in the state space from the start
frame; the script compares the model's predicted outcome of that plan and of the recorded (goal-reaching)
actions with the simulator's, and prints the per-feature RMSE of the predicted state after the recorded
actions beside the state read from the goal frame.

    python scripts/diagnose-cem.py checkpoints/pusht_state_head_kp5.safetensors --seed 2 --episodes 40
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from cape_sims.pusht import GENERATOR, STATE_NAMES, PushTSim, PushTState

from cape import load_checkpoint
from cape.envs.pusht import PushT, goal_distance
from cape.eval.episodes import GoalEpisode, make_episodes
from cape.model import CapeModel
from cape.plan.cem import DEFAULTS, Bounds, CEMConfig, goal_tokens, plan, space_distance
from cape.state import state_features


def standardised(model: CapeModel, state: PushTState) -> torch.Tensor:
    raw = state_features(state.vector[None].astype(np.float32), STATE_NAMES, GENERATOR)[0]
    return (torch.from_numpy(raw) - model.state_mean) / model.state_std


def rollout(sim: PushTSim, start: PushTState, actions: np.ndarray) -> PushTState:
    sim.set_state(start)
    for a in actions:
        sim.step(np.asarray(a, dtype=np.float64))
    return sim.state()


@torch.no_grad()
def one_goal(model: CapeModel, sim: PushTSim, ep: GoalEpisode, seed: int, iterations: int) -> dict[str, float]:
    sim.set_state(ep.start)
    ctx = model.context(torch.from_numpy(sim.render()[None]))
    goal = goal_tokens(model, model.context(torch.from_numpy(ep.goal_frame[None])), "state")[0]
    cfg = CEMConfig(iterations=iterations, space="state")  # the CEM defaults otherwise
    acts = plan(model, ctx, goal[None], cfg, bounds=Bounds.symmetric(80.0, 2), seeds=[seed])[0][0].numpy()

    def predicted(raw: np.ndarray) -> torch.Tensor:
        a = model.normalize_actions(torch.as_tensor(raw, dtype=torch.float32)[None])
        return model.read_state(model.predict_final(ctx, a))[0]

    real = rollout(sim, ep.start, acts)
    d = lambda u, v: float(space_distance(model, u, v, "state"))  # noqa: E731
    p_cem, p_rec, true_goal = predicted(acts), predicted(ep.recorded), standardised(model, ep.goal)
    return {"predicted cost, CEM plan": d(p_cem, goal), "predicted cost, recorded": d(p_rec, goal),
            "real cost, CEM plan": d(standardised(model, real), true_goal),
            "prediction error, CEM plan": d(p_cem, standardised(model, real)),
            "prediction error, recorded": d(p_rec, true_goal), "goal read error": d(goal, true_goal),
            "CEM plan reaches the goal": float(goal_distance(real, ep.goal) < 1)}


@torch.no_grad()
def feature_rmse(model: CapeModel, sim: PushTSim, eps: list[GoalEpisode]) -> tuple[np.ndarray, np.ndarray]:
    """(F,) raw-unit RMSE of the predicted state after the recorded actions, and of the goal frame's read."""
    pred, read = [], []
    for ep in eps:
        sim.set_state(ep.start)
        ctx = model.context(torch.from_numpy(sim.render()[None]))
        a = model.normalize_actions(torch.as_tensor(ep.recorded, dtype=torch.float32)[None])
        truth = standardised(model, ep.goal)
        pred.append(model.read_state(model.predict_final(ctx, a))[0] - truth)
        goal_ctx = model.context(torch.from_numpy(ep.goal_frame[None]))
        read.append(model.read_state(model.encode_state(goal_ctx))[0] - truth)
    std = model.state_std.numpy()
    return [np.sqrt(np.mean(np.square(torch.stack(x).numpy()), 0)) * std for x in (pred, read)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--iterations", type=int, default=DEFAULTS.iterations)
    args = p.parse_args()
    torch.set_num_threads(1)
    model, sim = load_checkpoint(args.checkpoint), PushT(image_size=96)
    eps = [e for e in make_episodes(sim, args.seed, args.episodes) if e.block_moving]
    rows = [one_goal(model, sim, ep, i, args.iterations) for i, ep in enumerate(eps)]
    print(f"{len(rows)} block-moving goals of seed {args.seed}, J = {args.iterations}")
    for key in rows[0]:
        v = np.array([r[key] for r in rows])
        print(f"  {key:28s} median {np.median(v):7.3f}  mean {v.mean():7.3f}")
    start = np.array([e.start.vector for e in eps])
    goal = np.array([e.goal.vector for e in eps])
    print("copy baseline RMSE (start as the goal) agent xy, block xy, angle:",
          np.sqrt(((goal - start) ** 2).mean(0)).round(2).tolist())
    for name, a, b in zip(model.config.state_features, *feature_rmse(model, sim, eps), strict=True):
        print(f"  {name:18s} RMSE predicted (recorded actions) {a:8.3f}   read from the goal frame {b:8.3f}")


if __name__ == "__main__":
    main()
