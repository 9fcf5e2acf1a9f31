"""`cape fit-keypoints`: give a checkpoint a keypoint net fitted on a dataset's frames alone (no label, no state
column), which its inverse head then reads beside the state token."""

from __future__ import annotations

import argparse

from cape.cli.head_fit import add_fit_args, add_validation_args, run_fit


def register(sub: argparse._SubParsersAction) -> None:
    from cape.train.keypoints import KeypointFitConfig

    d = KeypointFitConfig()
    p = sub.add_parser("fit-keypoints", help="fit a keypoint net (points that follow what moves) on a dataset's "
                                             "frames; then `cape fit-inverse` fits the head that reads them")
    add_fit_args(p, d, checkpoint="the model to give the net (its other weights stay frozen; its inverse head is "
                                  "dropped, since the head's input widens)",
                 data="native datasets (frames of episodes; no state needed)", mlp=False)
    p.add_argument("--keypoints", type=int, default=d.keypoints, help="K, the points the net finds")
    p.add_argument("--width", type=int, default=d.width, help="the net's conv channels")
    p.add_argument("--batch", type=int, default=d.batch, help="(source, target) frame pairs per step")
    p.add_argument("--gap", type=int, default=d.gap, help="the target frame is 1..GAP frames from the source")
    p.add_argument("--foreground", type=float, default=d.foreground,
                   help="weight of the pixels that differ from the average frame, as `cape train --recon-foreground`")
    p.add_argument("--sigma", type=float, default=d.sigma, help="width of each drawn point, in [-1, 1] image units")
    p.add_argument("--concentration", type=float, default=d.concentration,
                   help="weight of each heatmap's spread (its mean squared distance from its point): one mode each")
    p.add_argument("--separation", type=float, default=d.separation,
                   help="weight of the points' pairwise overlap (their drawn Gaussians): points spread over the parts")
    p.add_argument("--prior-ramp", type=float, default=d.prior_ramp,
                   help="the two priors' weights rise from 0 over this fraction of the steps (a map sharpened early "
                        "stays where it is)")
    add_validation_args(p, d)
    p.set_defaults(func=_fit)


def _fit(args: argparse.Namespace) -> int:
    from cape.cli.common import options
    from cape.train.keypoints import KeypointFitConfig, fit_keypoints

    run_fit(args, "fit-keypoints", "keypoint_fit", fit_keypoints, options(KeypointFitConfig, args))
    print(f"model: {args.out} (then `cape fit-inverse --checkpoint {args.out}` fits the head that reads the points)")
    return 0
