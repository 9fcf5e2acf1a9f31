"""What `cape fit-dynamics`, `cape fit-inverse` and `cape fit-keypoints` share: a head fitted on a frozen
checkpoint, written to a new one with the fit in its metadata."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the commands import torch only when they run
    from cape.data.format import Dataset
    from cape.model import CapeModel

Fit = Callable[["CapeModel", Sequence["Dataset"], Any], tuple["CapeModel", list[dict]]]


def add_fit_args(p: argparse.ArgumentParser, defaults: Any, checkpoint: str, data: str, mlp: bool = True) -> None:
    """--checkpoint, --data, --out, --threads, and the loop's knobs every fit has (`defaults`: its config); with
    `mlp`, the head's --hidden and --layers."""
    p.add_argument("--checkpoint", required=True, help=checkpoint)
    p.add_argument("--data", required=True, nargs="+", help=data)
    p.add_argument("--out", required=True, type=Path, help="the new checkpoint (.safetensors)")
    p.add_argument("--steps", type=int, default=defaults.steps)
    p.add_argument("--lr", type=float, default=defaults.lr)
    if mlp:
        p.add_argument("--hidden", type=int, default=defaults.hidden)
        p.add_argument("--layers", type=int, default=defaults.layers)
    p.add_argument("--val-every", type=int, default=defaults.val_every)
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def add_validation_args(p: argparse.ArgumentParser, defaults: Any) -> None:
    """--weight-decay, --val-fraction and --val-pairs, for a fit whose config (`defaults`) has them."""
    p.add_argument("--weight-decay", type=float, default=defaults.weight_decay)
    p.add_argument("--val-fraction", type=float, default=defaults.val_fraction,
                   help="held-out episodes (the trainer's split)")
    p.add_argument("--val-pairs", type=int, default=defaults.val_pairs, help="validation pairs, drawn once")


def run_fit(args: argparse.Namespace, command: str, key: str, fit: Fit, cfg: Any) -> CapeModel:
    """Fit on --checkpoint's model and --data, write --out with the fit recorded under `key`; the fitted model."""
    import torch

    from cape.checkpoint import load_checkpoint, save_checkpoint
    from cape.data.format import open_dataset
    from cape.train.head_fit import best_row, fit_summary

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.out.suffix != ".safetensors" or args.out.is_dir():
        raise ValueError(f"--out {args.out}: pass a checkpoint file name ending in .safetensors")
    source = load_checkpoint(args.checkpoint)
    model, log = fit(source, [open_dataset(d) for d in args.data], cfg)
    meta = dict(source.checkpoint_info.metadata) if source.checkpoint_info else {}
    meta[key] = {**fit_summary(cfg, log, args.data), "checkpoint": str(args.checkpoint),
                 "command": f"cape {command} " + " ".join(sys.argv[2:])}
    save_checkpoint(model, args.out, metadata=meta)
    print(json.dumps({"kept": best_row(log), "last": log[-1]}))  # the head keeps its best validated weights
    return model
