"""`cape fit-dynamics`: give a checkpoint a state dynamics head fitted on a dataset's state column, or with
`--keypoints` a keypoint dynamics head fitted on its keypoint net's points of the frames."""

from __future__ import annotations

import argparse

from cape.cli.head_fit import add_fit_args, run_fit


def register(sub: argparse._SubParsersAction) -> None:
    from cape.train.dynamics import DynamicsFitConfig

    d = DynamicsFitConfig()
    p = sub.add_parser("fit-dynamics", help="fit a state dynamics head (plan with --space dynamics) on a dataset's "
                                            "state and action columns; minutes on a CPU, no images")
    add_fit_args(p, d, checkpoint="a model with a state head (cape train --state-weight W)",
                 data="native datasets with a state column (their frames are not read: any image size will do)")
    p.add_argument("--batch", type=int, default=d.batch, help="rollout windows per step")
    p.add_argument("--horizon", type=int, default=d.horizon, help="steps of each training rollout")
    p.add_argument("--frame", default=None, help="how the head sees the state (cape.dynamics; default: the one "
                                                 "registered for the data's generator, else residual)")
    p.add_argument("--keypoints", action="store_true",
                   help="fit how the model's keypoints (`cape fit-keypoints`) move, from the frames and actions (no "
                        "state column read); plan with --space keypoints")
    p.add_argument("--with-state", action="store_true",
                   help="with --keypoints: the head also rolls out the state head's features (the robot's own state, "
                        "read from the data's state column to fit, from the frame to plan), and the space counts them")
    p.add_argument("--allow-robot-state", action="store_true",
                   help="fit even when the state is the robot's own (no object in it): such a head plans the "
                        "straight line, and the model's default space becomes it")
    p.set_defaults(func=_fit)


def _fit(args: argparse.Namespace) -> int:
    from cape.train.dynamics import DynamicsFitConfig, fit_dynamics
    from cape.train.keypoints import fit_keypoint_dynamics

    cfg = DynamicsFitConfig(steps=args.steps, batch=args.batch, horizon=args.horizon, lr=args.lr, hidden=args.hidden,
                            layers=args.layers, frame=args.frame, val_every=args.val_every, seed=args.seed,
                            allow_robot_state=args.allow_robot_state, with_state=args.with_state)
    if args.keypoints:
        run_fit(args, "fit-dynamics", "keypoint_dynamics_fit", fit_keypoint_dynamics, cfg)
        print(f"model: {args.out} (plan with --space keypoints, its default space now)")
        return 0
    model = run_fit(args, "fit-dynamics", "dynamics_fit", fit_dynamics, cfg)
    print(f"model: {args.out} (frame {model.config.dynamics_frame}; plan with --space dynamics)")
    return 0
