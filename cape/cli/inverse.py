"""`cape fit-inverse`: give a checkpoint an inverse dynamics head fitted on its own state tokens of a dataset's
frames and the recorded actions (no state column: pixels and actions alone)."""

from __future__ import annotations

import argparse

from cape.cli.head_fit import add_fit_args, add_validation_args, run_fit


def register(sub: argparse._SubParsersAction) -> None:
    from cape.train.inverse import InverseFitConfig

    d = InverseFitConfig()
    p = sub.add_parser("fit-inverse", help="fit an inverse dynamics head (plan with `cape eval mpc --planner "
                                           "inverse`) on a dataset's frames and actions; the model stays frozen")
    add_fit_args(p, d, checkpoint="the model whose state tokens the head reads",
                 data="native datasets (frames and actions; no state needed)")
    p.add_argument("--batch", type=int, default=d.batch, help="(start, goal) pairs per step")
    add_validation_args(p, d)
    p.add_argument("--encode-batch", type=int, default=d.encode_batch, help="frames per encoder forward")
    p.set_defaults(func=_fit)


def _fit(args: argparse.Namespace) -> int:
    from cape.cli.common import options
    from cape.train.inverse import InverseFitConfig, fit_inverse

    run_fit(args, "fit-inverse", "inverse_fit", fit_inverse, options(InverseFitConfig, args))
    print(f"model: {args.out} (plan with `cape eval mpc --planner inverse`)")
    return 0
