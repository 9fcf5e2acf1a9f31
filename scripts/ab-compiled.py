"""Issue 25 lever 1 A/B, alternating: the CEM plan with `CapeModel.decode_final` (`predict_final`'s forward) eager
and compiled by inductor (default mode, `dynamic=False`, as CAPE_COMPILE does), one plan of each in turn for
--rounds rounds, so the VM's drifting speed slows both alike (scripts/ab-compile.py times eager, then compiled).
The first compiled plan, which compiles, is the untimed warm-up.

`--packed-op` tries the two levers together: under compile, `cape.fused`'s packed oneDNN linear (bias and GELU in
the GEMM) becomes an op inductor does not trace into (a `torch.library` custom op, defined here, not in the
package), so inductor fuses what lies between the GEMMs and the GEMMs keep their packed weights.

`--freezing` compiles with inductor's freezing: the weights become constants of the graph, which inductor lays out
once for oneDNN's linear and folds the bias and GELU into, beside its own fusion of the norms, adds and softmax.

    PYTHONPATH=. python scripts/ab-compiled.py --cells paper:projected:bf16:1 paper:projected:bf16:5 \\
        demo:latent:bf16:5 --rounds 9 --threads 2 [--packed-op | --freezing]
"""

from __future__ import annotations

import sys

import torch
from ab_common import run_cells
from torch import nn

from cape import fused
from cape.model import CapeModel

EAGER = CapeModel.decode_final
COMPILED = torch.compile(EAGER, dynamic=False)
_BY_WEIGHT: dict[tuple, tuple[torch.Tensor, int, torch.Tensor]] = {}


@torch.library.custom_op("cape_ab::packed_linear", mutates_args=())
def packed_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, post_op: str) -> torch.Tensor:
    """oneDNN's linear on `weight` laid out once (keyed by its storage and version), `post_op` on its accumulators."""
    key = (weight.data_ptr(), tuple(weight.shape), weight.stride(), weight.dtype)
    hit = _BY_WEIGHT.get(key)
    if hit is None or hit[1] != weight._version:
        source = weight.detach()
        hit = _BY_WEIGHT[key] = (source, weight._version, torch.ops.mkldnn._reorder_linear_weight(source))
    return torch.ops.mkldnn._linear_pointwise(x, hit[2], bias, post_op, [], "none" if post_op == "gelu" else "")


@packed_linear.register_fake
def _(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, post_op: str) -> torch.Tensor:
    return x.new_empty((*x.shape[:-1], weight.shape[0]))


def install_packed_op() -> None:
    """Under compile, `cape.fused.linear` / `linear_gelu` call `packed_linear` instead of their plain form."""
    eager_fusable, eager_onednn = fused.fusable, fused._onednn

    def fusable(x: torch.Tensor, layer: nn.Linear) -> bool:
        if torch.compiler.is_compiling():
            return (layer.bias is not None and fused.available() and x.device.type == "cpu"
                    and x.dtype == layer.weight.dtype == torch.bfloat16)
        return eager_fusable(x, layer)

    def onednn(x: torch.Tensor, owner: nn.Module, name: str, weight: torch.Tensor, bias: torch.Tensor,
               post_op: str) -> torch.Tensor:
        if torch.compiler.is_compiling():
            return packed_linear(x, weight, bias, post_op)
        return eager_onednn(x, owner, name, weight, bias, post_op)

    fused.fusable, fused._onednn = fusable, onednn


def use(compiled: bool) -> None:
    CapeModel.decode_final = COMPILED if compiled else EAGER  # type: ignore[method-assign]


def flag(name: str) -> bool:
    """Whether `name` is on the command line (taken off it, for run_cells' parser)."""
    given = name in sys.argv
    if given:
        sys.argv.remove(name)
    return given


def main() -> None:
    packed_op, freezing = flag("--packed-op"), flag("--freezing")
    if packed_op:
        install_packed_op()
    torch._inductor.config.freezing = freezing
    run_cells(__doc__, use, ("eager", "compiled"), {"mode": "default", "packed_op": packed_op, "freezing": freezing})


if __name__ == "__main__":
    main()
