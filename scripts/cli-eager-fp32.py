#!/usr/bin/env python
"""The `cape` command line with fp32 taken out of `cape.fused.FUSED_DTYPES`: fp32 on the eager path, as before
session 21, for closed-loop A/B checks of that lever (docs/benchmarks.md, "Session 21").

    python scripts/cli-eager-fp32.py eval mpc --env pusht --seed 1 --episodes 20 --threads 1
"""

from __future__ import annotations

import sys

import torch

from cape import fused
from cape.cli import main

if __name__ == "__main__":
    fused.FUSED_DTYPES = tuple(d for d in fused.FUSED_DTYPES if d != torch.float32)
    sys.exit(main(sys.argv[1:]))
