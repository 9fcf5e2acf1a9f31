#!/usr/bin/env python
"""Issue 25 lever A/B on a trained checkpoint: its default plan (space, H, N, J) from the example frames, with
cape.fused's kernels (`FUSED_DTYPES` as this build and CPU have them) against the eager path (`FUSED_DTYPES`
empty), in alternation in one process (`ab_common.compare_checkpoint`; `ab-fused.py` does the same for random-weight
cells).

    python scripts/ab-fused-plan.py --checkpoint cape/assets/pusht_pixels.safetensors --dtype fp32 --threads 2
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from ab_common import compare_checkpoint

from cape import PUSHT_CHECKPOINT, fused

DEFAULT = fused.FUSED_DTYPES  # what this build and CPU fuse


def allow_fused(model: object, on: bool) -> None:
    fused.FUSED_DTYPES = DEFAULT if on else ()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--checkpoint", type=Path, default=PUSHT_CHECKPOINT)
    p.add_argument("--dtype", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    row = compare_checkpoint(args.checkpoint, args.dtype == "bf16", args.rounds, allow_fused, ("eager", "fused"))
    print({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()})


if __name__ == "__main__":
    main()
