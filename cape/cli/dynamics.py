"""`cape fit-dynamics`: give a checkpoint a state dynamics head fitted on a dataset's state column."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from cape.train.dynamics import DynamicsFitConfig

    d = DynamicsFitConfig()
    p = sub.add_parser("fit-dynamics", help="fit a state dynamics head (plan with --space dynamics) on a dataset's "
                                            "state and action columns; minutes on a CPU, no images")
    p.add_argument("--checkpoint", required=True, help="a model with a state head (cape train --state-weight W)")
    p.add_argument("--data", required=True, nargs="+", help="native datasets with a state column (their frames are "
                                                           "not read: any image size will do)")
    p.add_argument("--out", required=True, type=Path, help="the new checkpoint (.safetensors)")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch, help="rollout windows per step")
    p.add_argument("--horizon", type=int, default=d.horizon, help="steps of each training rollout")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--hidden", type=int, default=d.hidden)
    p.add_argument("--layers", type=int, default=d.layers)
    p.add_argument("--frame", default=None, help="how the head sees the state (cape.dynamics; default: the one "
                                                 "registered for the data's generator, else residual)")
    p.add_argument("--val-every", type=int, default=d.val_every)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--allow-robot-state", action="store_true",
                   help="fit even when the state is the robot's own (no object in it): such a head plans the "
                        "straight line, and the model's default space becomes it")
    p.set_defaults(func=_fit)


def _fit(args: argparse.Namespace) -> int:
    import torch

    from cape.checkpoint import load_checkpoint, save_checkpoint
    from cape.data.format import open_dataset
    from cape.train.dynamics import DynamicsFitConfig, fit_dynamics, fit_summary

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.out.suffix != ".safetensors" or args.out.is_dir():
        raise ValueError(f"--out {args.out}: pass a checkpoint file name ending in .safetensors")
    cfg = DynamicsFitConfig(steps=args.steps, batch=args.batch, horizon=args.horizon, lr=args.lr, hidden=args.hidden,
                            layers=args.layers, frame=args.frame, val_every=args.val_every, seed=args.seed,
                            allow_robot_state=args.allow_robot_state)
    source = load_checkpoint(args.checkpoint)
    model, log = fit_dynamics(source, [open_dataset(d) for d in args.data], cfg)
    meta = dict(source.checkpoint_info.metadata) if source.checkpoint_info else {}
    meta["dynamics_fit"] = {**fit_summary(cfg, log, args.data), "checkpoint": str(args.checkpoint),
                            "command": "cape fit-dynamics " + " ".join(sys.argv[2:])}
    save_checkpoint(model, args.out, metadata=meta)
    print(json.dumps(log[-1]))
    print(f"model: {args.out} (frame {model.config.dynamics_frame}; plan with --space dynamics)")
    return 0
