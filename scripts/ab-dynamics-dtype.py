#!/usr/bin/env python
"""Issue 25 lever A/B on a trained bf16 checkpoint: its dynamics heads' MLPs in bf16 (what `CapeModel.cast` gives
since session 22) against the same MLPs in fp32 (before), the states fp32 in both, in alternation in one process
(`ab_common.compare_checkpoint`: the default plan from the example frames, the CEM plan alone timed).

    python scripts/ab-dynamics-dtype.py --checkpoint cape/assets/pusht_pixels.safetensors --threads 2
"""

from __future__ import annotations

import torch
from ab_common import run_checkpoint

from cape import CapeModel


def mlps_in_bf16(model: CapeModel, on: bool) -> None:
    for head in model.dynamics_heads():
        head.cast(torch.bfloat16 if on else torch.float32)


if __name__ == "__main__":
    run_checkpoint(__doc__ or "", mlps_in_bf16, ("fp32_mlp", "bf16_mlp"), "bf16")
