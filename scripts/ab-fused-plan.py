#!/usr/bin/env python
"""Issue 25 lever A/B on a trained checkpoint: its default plan (space, H, N, J) from the example frames, with
cape.fused's kernels (`FUSED_DTYPES` as this build and CPU have them) against the eager path (`FUSED_DTYPES`
empty), in alternation in one process (`ab_common.compare_checkpoint`; `ab-fused.py` does the same for random-weight
cells).

    python scripts/ab-fused-plan.py --checkpoint cape/assets/pusht_pixels.safetensors --dtype fp32 --threads 2
"""

from __future__ import annotations

from ab_common import run_checkpoint

from cape import fused

DEFAULT = fused.FUSED_DTYPES  # what this build and CPU fuse


def allow_fused(model: object, on: bool) -> None:
    fused.FUSED_DTYPES = DEFAULT if on else ()


if __name__ == "__main__":
    run_checkpoint(__doc__ or "", allow_fused, ("eager", "fused"), "fp32")
