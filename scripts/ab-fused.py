"""Issue 25 lever A/B: cape.fused's oneDNN kernels (GEMM post-ops, packed weights) against eager, one process.

For each preset, dtype and horizon: the same cached-K/V CEM plan (random weights, random encoder features,
fixed seeds), planned eager and fused in alternation for `--rounds` rounds (so a noisy neighbour slows both
alike), the medians of each and the median of the per-round ratios, and the plans' agreement (the largest
|difference| of the raw actions and of the per-iteration best costs).

    python scripts/ab-fused.py --cells paper:projected:bf16:1 paper:projected:bf16:5 demo:latent:bf16:5 \
        --rounds 9 --threads 2
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from ab_common import alternate, finish

from cape import fused

ONEDNN = fused._ONEDNN_BF16


def allow_fused(on: bool) -> None:
    fused._ONEDNN_BF16 = ONEDNN and on


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", nargs="+", default=["paper:projected:bf16:1", "paper:projected:bf16:5"],
                   help="preset:space:dtype:horizon")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    finish(args, [alternate(c, args.rounds, allow_fused, ("eager", "fused")) | {"onednn_bf16": ONEDNN}
                  for c in args.cells])


if __name__ == "__main__":
    main()
