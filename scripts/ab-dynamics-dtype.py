#!/usr/bin/env python
"""Issue 25 lever A/B on a trained bf16 checkpoint: its dynamics heads' MLPs in bf16 (what `CapeModel.cast` gives
since session 22) against the same MLPs in fp32 (before), the states fp32 in both, in alternation in one process
(`ab_common.compare_checkpoint`: the default plan from the example frames, the CEM plan alone timed).

    python scripts/ab-dynamics-dtype.py --checkpoint cape/assets/pusht_pixels.safetensors --threads 2
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from ab_common import compare_checkpoint

from cape import PUSHT_CHECKPOINT, CapeModel


def mlps_in_bf16(model: CapeModel, on: bool) -> None:
    for head in model.dynamics_heads():
        head.cast(torch.bfloat16 if on else torch.float32)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--checkpoint", type=Path, default=PUSHT_CHECKPOINT)
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    row = compare_checkpoint(args.checkpoint, True, args.rounds, mlps_in_bf16, ("fp32_mlp", "bf16_mlp"))
    print({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()})


if __name__ == "__main__":
    main()
