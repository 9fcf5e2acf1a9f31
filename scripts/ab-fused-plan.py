#!/usr/bin/env python
"""Issue 25 lever A/B on a trained checkpoint: its default plan (space, H, N, J) from the example frames, with
cape.fused's kernels (`FUSED_DTYPES` as this build and CPU have them) against the eager path (`FUSED_DTYPES`
empty), in alternation in one process (`ab_common.compare`, as `ab-fused.py` does for random-weight cells).

    python scripts/ab-fused-plan.py --checkpoint cape/assets/pusht_pixels.safetensors --dtype fp32 --threads 2
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from ab_common import compare

from cape import PUSHT_CHECKPOINT, fused
from cape.checkpoint import load_model
from cape.images import read_frame
from cape.plan.cem import CEMConfig, goal_tokens, model_default_space

FRAMES = Path(__file__).resolve().parents[1] / "clients" / "examples"
DEFAULT = fused.FUSED_DTYPES  # what this build and CPU fuse


def allow_fused(on: bool) -> None:
    fused.FUSED_DTYPES = DEFAULT if on else ()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--checkpoint", type=Path, default=PUSHT_CHECKPOINT)
    p.add_argument("--dtype", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.checkpoint, bf16=args.dtype == "bf16")
    cfg = CEMConfig(space=model_default_space(model.config))
    frame, goal = (read_frame(FRAMES / f"{n}.png")[None] for n in ("frame", "goal"))
    with torch.no_grad():
        ctx, goal_ctx = model.context(frame), model.context(goal)
        row = compare(model, ctx, goal_tokens(model, goal_ctx, cfg.space), cfg, args.rounds, allow_fused,
                      ("eager", "fused"))
    print({"checkpoint": args.checkpoint.name, "dtype": args.dtype, "space": cfg.space,
           **{k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}})


if __name__ == "__main__":
    main()
