"""`cape eval mpc --env ENV`: closed-loop MPC in a registered environment's simulator (cape/eval/mpc.py plays
it), with the environment's baselines, the oracle, the variants and the latency runs on the same episodes.

    cape eval mpc --env pusht --checkpoint runs/demo/model.safetensors --episodes 50 --gif episode.gif
"""

from __future__ import annotations

import argparse
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from cape_client.gif import save_gif

from cape.atomic import write_json
from cape.checkpoint import load_model
from cape.cli.common import add_common_args
from cape.compiled import compile_predictor
from cape.envs import Env, get_env
from cape.envs.base import EnvSpec, GoalEpisode
from cape.eval.episodes import make_episodes, moving_episodes, step_budget
from cape.eval.mpc import (
    MethodResult,
    baselines,
    evaluate,
    latency_report,
    latency_runs,
    paired_tests,
    print_latency,
    variant_grid,
)
from cape.eval.policies import PLANNERS, LocalPolicy, MPCOptions, OracleMPC, make_policy, spec_bounds
from cape.eval.ranking import rank_costs
from cape.eval.sources import env_for
from cape.model import CapeModel
from cape.plan.cem import COST_MODES, COST_SPACES, model_default_space, model_spaces
from cape.plan.inverse import model_default_planner


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mpc", help="closed-loop MPC in a simulator (--env; DINO-WM protocol) with baselines")
    add_common_args(p, episodes=50, data=False)
    d = MPCOptions()
    # --horizon, --execute, --shrink, --goal-steps, --space: unset, the environment's (EnvSpec.planning), else
    # the planner's (MPCOptions)
    p.add_argument("--horizon", type=int, default=None, help=f"H: planned actions (default: the env's, else "
                   f"{d.horizon})")
    p.add_argument("--execute", type=int, default=None,
                   help=f"m: actions executed before replanning (default: the env's, else {d.execute})")
    p.add_argument("--shrink", action=argparse.BooleanOptionalAction, default=None,
                   help="plan horizon = steps left to the goal (--goal-steps; at least 1); default: the env's, "
                        f"else {'on' if d.shrink else 'off'}")
    p.add_argument("--cost", choices=list(COST_MODES), default=d.cost)
    p.add_argument("--space", choices=list(COST_SPACES), default=None,
                   help="cost space: latent (decoder output), projected (the paper's g space), state (the state "
                        "head's features; models trained with --state-weight) or dynamics (the state rolled out by "
                        "the dynamics head; `cape fit-dynamics`); default: the env's (metaworld-reach: latent), "
                        "else the model's (dynamics for a model with a dynamics head, else latent)")
    p.add_argument("--planner", choices=list(PLANNERS), default=None,
                   help="cem: CEM on the decoder's predictions in --space; inverse: the inverse dynamics head's "
                        "proposal, no search (models with one: `cape fit-inverse`; its --execute default: 1); "
                        "default: the model's (inverse for a model with that head and no dynamics head)")
    p.add_argument("--samples", type=int, default=d.samples)
    p.add_argument("--elites", type=int, default=d.elites)
    p.add_argument("--iterations", type=int, default=d.iterations)
    p.add_argument("--init-std", type=float, default=d.init_std, help="CEM's sigma^0 (normalised units)")
    p.add_argument("--bf16", action="store_true", help="plan with the weights cast to bf16")
    p.add_argument("--compile", action="store_true",
                   help="the predictor through inductor for the plan's N x H shape (cape/compiled.py): faster "
                        "latent / projected plans after a one-time compile; other shapes (a shrinking H) eager")
    p.add_argument("--no-warm-start", action="store_true")
    p.add_argument("--goal-steps", type=int, default=None,
                   help="goal this many model steps ahead (default: the env's; PushT 5, DINO-WM's 25 env steps; "
                        "10 is harder)")
    p.add_argument("--moving-only", action="store_true",
                   help="evaluate only goals where the task's objects move (PushT: the block > 20 px or > pi/9), "
                        "the first --episodes of them in the seed's stream, as expert-demo goals are")
    p.add_argument("--max-steps", type=int, default=None, help="budget in model steps (default: 3x --goal-steps)")
    p.add_argument("--oracle", action="store_true",
                   help="also run the ceiling: the same CEM with the real simulator as world model")
    p.add_argument("--oracle-episodes", type=int, default=50, help="the oracle's episodes (the first of them)")
    p.add_argument("--oracle-samples", type=int, default=64, help="the oracle's N (each one a simulator rollout)")
    p.add_argument("--oracle-iterations", type=int, default=5, help="the oracle's J")
    p.add_argument("--gif", type=Path, default=None, help="save one CAPE episode: current frame | goal")
    p.add_argument("--gif-episode", type=int, default=0)
    p.add_argument("--latency-steps", type=int, default=None, metavar="D",
                   help="also run CAPE with plans that take D model steps while the simulator runs on, blocking "
                        "(the robot holds still) and overlapping (it plans during its chunk's last D steps, with "
                        "their actions as the plan's prefix), paired on the same episodes")
    p.add_argument("--variants", action="store_true",
                   help="also run the receding-horizon variants (m, shrink, cost) on the same episodes")
    p.set_defaults(func=run)


def env_defaults(args: argparse.Namespace, spec: EnvSpec) -> None:
    """Fill the planning flags left unset from the environment's defaults, then the planner's."""
    planner, env = MPCOptions(), spec.planning
    if args.execute is None and args.planner:  # the planner's own m first (set from the model by `run`)
        args.execute = PLANNERS[args.planner].execute
    for name in ("horizon", "execute", "shrink", "goal_steps"):
        if getattr(args, name) is None:
            chosen = getattr(env, name)
            setattr(args, name, getattr(planner, name) if chosen is None else chosen)
    args.space = args.space or env.space


def options_from(args: argparse.Namespace) -> MPCOptions:
    return MPCOptions(horizon=args.horizon, execute=args.execute, shrink=args.shrink, cost=args.cost,
                      samples=args.samples, elites=args.elites, iterations=args.iterations,
                      init_std=args.init_std, bf16=args.bf16, warm_start=not args.no_warm_start,
                      space=args.space, goal_steps=args.goal_steps, planner=args.planner)


def oracle_options(opts: MPCOptions, args: argparse.Namespace) -> MPCOptions:
    """CAPE's CEM schedule with the oracle's (smaller) N and J; sigma^0 = 1 in its 40 px units."""
    return replace(opts, samples=args.oracle_samples, iterations=args.oracle_iterations,
                   elites=min(opts.elites, args.oracle_samples), init_std=1.0)


def oracle(env: Env, episodes: list[GoalEpisode], opts: MPCOptions, args: argparse.Namespace) -> MethodResult:
    world = get_env(env.name)(env.image_size, env.hold_steps)  # a second simulator to roll candidates out in
    policy = OracleMPC(env, world, oracle_options(opts, args), args.seed)
    return evaluate(env, episodes[: args.oracle_episodes], policy, "oracle", args.max_steps)


def compile_untimed(model: CapeModel, opts: MPCOptions) -> None:
    """The predictor compiled for the plan's N x H shape now, on a black frame, so no episode's plan time has it."""
    step = compile_predictor(model.eval())
    step.allow(batch=1, samples=opts.samples, horizon=opts.horizon)
    seconds = step.warm()
    print(f"compiled the predictor for N = {opts.samples}, H = {opts.horizon} in {seconds:.1f} s (untimed)")


def run(args: argparse.Namespace) -> int:
    model = load_model(args.checkpoint, args.threads, args.bf16)
    env = env_for(model, args.env, args.image_size)
    args.planner = args.planner or model_default_planner(model.config)
    env_defaults(args, env.spec)
    args.max_steps = args.max_steps or step_budget(args.goal_steps)
    args.space = args.space or model_default_space(model.config)
    opts = options_from(args)
    if args.compile:
        compile_untimed(model, opts)
    episodes = (moving_episodes if args.moving_only else make_episodes)(env, args.seed, args.episodes,
                                                                         args.goal_steps)
    gif_frames: list[np.ndarray] = []
    bounds = spec_bounds(env.spec)
    cape = evaluate(env, episodes, make_policy(model, opts, args.seed, bounds), "cape", args.max_steps,
                    (args.gif_episode, gif_frames) if args.gif else None)
    base = baselines(env, episodes, args.max_steps)
    if args.oracle:
        base["oracle"] = oracle(env, episodes, opts, args)
    variants = [(v, evaluate(env, episodes, LocalPolicy(model, v, args.seed, bounds), v.label(), args.max_steps))
                for v in (variant_grid(opts, model_spaces(model)) if args.variants else [])]
    delayed = {} if args.latency_steps is None else latency_runs(
        env, episodes, LocalPolicy(model, opts, args.seed, bounds), args.latency_steps, args.max_steps)
    ranking, moving = rank_costs(model, env, episodes, opts.space, opts.cost), [e.block_moving for e in episodes]
    print_report(env, episodes, opts, cape, base, variants, args)
    print_latency(delayed, moving)
    print(ranking.describe(moving))
    write_json(args.json, {**report(env, episodes, opts, cape, base, variants, args),
                           "latency": latency_report(delayed, moving, args.latency_steps),
                           "cost_ranking": ranking.summary(moving)})
    if args.gif and gif_frames:
        print(f"wrote {save_gif(args.gif, gif_frames)}")
    return 0


def print_report(env: Env, episodes: list[GoalEpisode], opts: MPCOptions, cape: MethodResult,
                 base: dict[str, MethodResult], variants: list[tuple[MPCOptions, MethodResult]],
                 args: argparse.Namespace) -> None:
    moving, headline = [e.block_moving for e in episodes], env.spec.headline_error
    only = " block-moving" if args.moving_only else ""
    print(f"{env.spec.title} closed-loop MPC: {len(episodes)}{only} episodes (seed {args.seed}), goal "
          f"{args.goal_steps} "
          f"model steps ({args.goal_steps * env.hold_steps} env steps) along a held-out trajectory, budget "
          f"{args.max_steps} model steps; success = reached at any step")
    rows = [(f"CAPE ({opts.label()})", cape)] + [(n.replace("_", " "), r) for n, r in base.items()]
    rows += [(f"  variant {v.label()}", r) for v, r in variants]
    w = max(len(label) for label, _ in rows)
    print(f"{'method':<{w}} {'n':>4} {'success %':>9} {f'block-moving % (n={sum(moving)})':>24} {'mean steps':>10} "
          f"{'plan ms/step':>12} {'ms/plan':>8} {'moving: final ' + headline.replace('_', ' '):>22}")
    for label, r in rows:
        print(f"{label:<{w}} {len(r.results):>4} {r.rate():>9.1f} {r.rate(moving):>24.1f} {r.mean_steps():>10.2f} "
              f"{r.ms_per_step():>12.1f} {r.ms_per_plan():>8.1f} {r.median_errors(moving)[headline]:>22.1f}")
    for name, p in paired_tests(cape, base, moving).items():
        print(f"CAPE vs {name.replace('_', ' ')}: McNemar p = {p['all']:.3g} (all), {p['block_moving']:.3g} "
              f"(block-moving)")


def report(env: Env, episodes: list[GoalEpisode], opts: MPCOptions, cape: MethodResult,
           base: dict[str, MethodResult], variants: list[tuple[MPCOptions, MethodResult]],
           args: argparse.Namespace) -> dict[str, Any]:
    moving = [e.block_moving for e in episodes]
    return {
        "success_rate": cape.rate(), "episodes": len(episodes),
        "block_moving": {"episodes": sum(moving), "success_rate": cape.rate(moving)},
        "baselines": {n: r.rate() for n, r in base.items()},
        "baselines_block_moving": {n: r.rate(moving) for n, r in base.items()},
        "baseline_episodes": {n: len(r.results) for n, r in base.items()},
        "mcnemar_p": paired_tests(cape, base, moving),
        "final_errors_block_moving": {n: r.median_errors(moving) for n, r in {"cape": cape, **base}.items()},
        "mean_steps": cape.mean_steps(), "plan_ms_per_step": cape.ms_per_step(),
        "plan_ms_per_plan": cape.ms_per_plan(), "options": asdict(opts),
        "oracle_options": asdict(oracle_options(opts, args)) if "oracle" in base else None,
        "protocol": {"seed": args.seed, "goal_steps": args.goal_steps, "stride": env.hold_steps,
                     "moving_only": args.moving_only,
                     "max_steps": args.max_steps, "success": "reached at any model step",
                     "checkpoint": str(args.checkpoint),
                     "max_goal_frame_error": max((e.frame_error for e in episodes), default=0.0)},
        "variants": [{"options": asdict(v), "success_rate": r.rate(), "block_moving_success_rate": r.rate(moving),
                      "mean_steps": r.mean_steps(), "plan_ms_per_step": r.ms_per_step()} for v, r in variants],
        "per_episode": [{"block_moving": e.block_moving, "cape": c.to_json(),
                         **{n: base[n].results[i].success for n in base if i < len(base[n].results)}}
                        for i, (e, c) in enumerate(zip(episodes, cape.results, strict=True))],
    }
