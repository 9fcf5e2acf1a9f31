"""Issue 25 lever A/B: cape.fused's oneDNN kernels (GEMM post-ops, packed weights) against eager, one process.

For each preset, dtype and horizon: the same cached-K/V CEM plan (random weights, random encoder features,
fixed seeds), planned eager and fused in alternation for `--rounds` rounds (so a noisy neighbour slows both
alike), the medians of each and the median of the per-round ratios, and the plans' agreement (the largest
|difference| of the raw actions and of the per-iteration best costs).

    python scripts/ab-fused.py --cells paper:projected:bf16:1 paper:projected:bf16:5 demo:latent:bf16:5 \
        --rounds 9 --threads 2
    python scripts/ab-fused.py --cells paper:projected:fp32:1 paper:projected:fp32:5 --rounds 5   # fp32 too
"""

from __future__ import annotations

from ab_common import run_cells

from cape import fused

DEFAULT = fused.FUSED_DTYPES  # what this build and CPU fuse


def allow_fused(on: bool) -> None:
    fused.FUSED_DTYPES = DEFAULT if on else ()


def main() -> None:
    run_cells(__doc__, allow_fused, ("eager", "fused"), {"fused_dtypes": [str(d) for d in DEFAULT]})


if __name__ == "__main__":
    main()
