"""`cape fit-inverse`: give a checkpoint an inverse dynamics head fitted on its own state tokens of a dataset's
frames and the recorded actions (no state column: pixels and actions alone)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from cape.train.inverse import InverseFitConfig

    d = InverseFitConfig()
    p = sub.add_parser("fit-inverse", help="fit an inverse dynamics head (plan with `cape eval mpc --planner "
                                           "inverse`) on a dataset's frames and actions; the model stays frozen")
    p.add_argument("--checkpoint", required=True, help="the model whose state tokens the head reads")
    p.add_argument("--data", required=True, nargs="+", help="native datasets (frames and actions; no state needed)")
    p.add_argument("--out", required=True, type=Path, help="the new checkpoint (.safetensors)")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch, help="(start, goal) pairs per step")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--hidden", type=int, default=d.hidden)
    p.add_argument("--layers", type=int, default=d.layers)
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="held-out episodes (the trainer's split)")
    p.add_argument("--val-every", type=int, default=d.val_every)
    p.add_argument("--val-pairs", type=int, default=d.val_pairs, help="validation pairs, drawn once")
    p.add_argument("--encode-batch", type=int, default=d.encode_batch, help="frames per encoder forward")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.set_defaults(func=_fit)


def _fit(args: argparse.Namespace) -> int:
    import torch

    from cape.checkpoint import load_checkpoint, save_checkpoint
    from cape.cli.common import options
    from cape.data.format import open_dataset
    from cape.train.inverse import InverseFitConfig, fit_inverse, fit_summary

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.out.suffix != ".safetensors" or args.out.is_dir():
        raise ValueError(f"--out {args.out}: pass a checkpoint file name ending in .safetensors")
    cfg = options(InverseFitConfig, args)
    source = load_checkpoint(args.checkpoint)
    model, log = fit_inverse(source, [open_dataset(d) for d in args.data], cfg)
    meta = dict(source.checkpoint_info.metadata) if source.checkpoint_info else {}
    meta["inverse_fit"] = {**fit_summary(cfg, log, args.data), "checkpoint": str(args.checkpoint),
                           "command": "cape fit-inverse " + " ".join(sys.argv[2:])}
    save_checkpoint(model, args.out, metadata=meta)
    print(json.dumps(log[-1]))
    print(f"model: {args.out} (plan with `cape eval mpc --planner inverse`)")
    return 0
