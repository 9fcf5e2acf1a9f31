#!/usr/bin/env python
"""Issue 25 lever A/B: the decoder's cross-attention over the cached K/V written out (scores by one batched matmul,
softmax, values by another) against the model's `F.scaled_dot_product_attention` (the CPU flash kernel), whole CEM
plans of random-weight cells in alternation (`ab_common.run_cells`). On the AMD EPYC the kernel alone was 1.2-1.5x
faster written out in bf16, and level or slower in fp32 (`scripts/attention-forms.py`).

    python scripts/ab-attention.py --cells paper:projected:bf16:1 paper:projected:bf16:5 demo:latent:bf16:5 --rounds 5
"""

from __future__ import annotations

from ab_common import run_cells, written_out

from cape.blocks import CrossAttention

MODEL = CrossAttention.forward


def arm(on: bool) -> None:
    CrossAttention.forward = written_out if on else MODEL  # type: ignore[method-assign]


if __name__ == "__main__":
    run_cells(__doc__ or "", arm, ("sdpa", "written_out"), {})
