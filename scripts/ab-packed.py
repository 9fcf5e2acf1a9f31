"""Issue 25 lever 3 A/B: every bf16 linear through oneDNN with its weight packed once (cape.fused), against
lever 2 alone (only the decoder MLP's first layer fused, its weight re-laid out per call), in one process.

"Lever 2" here re-creates the code before lever 3: `nn.Linear`s run `F.linear`, the MLP's first layer runs
`_linear_pointwise` on the plain weight, and the projection and state heads apply GELU on their own. Each cell
plans the same cached-K/V CEM problem (random weights and features, fixed seeds) both ways in alternation for
`--rounds` rounds, and reports the medians, the median per-round ratio and the plans' agreement.

    python scripts/ab-packed.py --cells paper:projected:bf16:1 paper:projected:bf16:5 demo:latent:bf16:5 \
        --rounds 9 --threads 2
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from ab_common import run_cells
from torch import nn

from cape import fused
from cape import model as cape_model

LEVER3 = fused.linear, fused.linear_gelu, fused.GeluMLP.forward


def lever2_linear(x: torch.Tensor, layer: nn.Linear, rows: slice | None = None) -> torch.Tensor:
    w, b = (layer.weight, layer.bias) if rows is None else (layer.weight[rows], layer.bias[rows])
    return F.linear(x, w, b)


def lever2_gelu(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    if fused.fusable(x, layer):  # the decoder MLP's first layer (GeluMLP's heads below do not come here)
        return torch.ops.mkldnn._linear_pointwise(x, layer.weight, layer.bias, "gelu", [], "none")
    return F.gelu(layer(x))


def lever2_head(self: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    return F.linear(F.gelu(F.linear(x, self[0].weight, self[0].bias)), self[2].weight, self[2].bias)


def use(lever3: bool) -> None:
    """Both the module's functions and the names `cape.model` imported them under."""
    linear, linear_gelu, head = LEVER3 if lever3 else (lever2_linear, lever2_gelu, lever2_head)
    fused.linear = cape_model.linear = linear
    fused.linear_gelu = cape_model.linear_gelu = linear_gelu
    fused.GeluMLP.forward = head


def main() -> None:
    run_cells(__doc__, use, ("lever2", "lever3"), {"onednn_bf16": fused.available()})


if __name__ == "__main__":
    main()
