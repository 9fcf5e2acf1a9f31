"""Fused CPU kernels for bf16 inference (issue 25): oneDNN's linear, its weights packed once, with its bias and
GELU inside the GEMM.

PyTorch's eager `F.gelu(linear(x))` on CPU makes three passes over the (rows, 4 d) output: addmm copies the
broadcast bias into it, the GEMM accumulates onto it, and GELU reads and writes it again, in bf16 through a
slow elementwise kernel. oneDNN's linear with a post-op (`torch.ops.mkldnn._linear_pointwise`, the kernel
inductor emits for the same pattern) applies bias and exact-erf GELU to the fp32 accumulators before the one
bf16 store. Eager bf16 GEMMs also re-lay the weight out for AMX on every call; `packed` does that once per
weight (`torch.ops.mkldnn._reorder_linear_weight`, what inductor's freezing does) and keeps it beside the
module until the weight changes. In bf16 on AMX that halves the decoder MLP's time (docs/benchmarks.md,
"Lever 2" and "Lever 3"); in fp32 the GEMM is the cost and fusing gains nothing, so fp32 keeps the eager path
and its bit-exact results.

The kernel has no autograd formula, so anything that needs a gradient takes the eager path too, and so does a
graph torch.compile traces (inductor fuses the same pattern on its own).
"""

from __future__ import annotations

import weakref

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["GeluMLP", "PackedLinear", "available", "fusable", "linear", "linear_gelu"]


def _onednn_bf16() -> bool:
    ops = torch.ops.mkldnn
    return (torch.backends.mkldnn.is_available() and hasattr(ops, "_linear_pointwise")
            and hasattr(ops, "_reorder_linear_weight") and bool(ops._is_mkldnn_bf16_supported()))


_ONEDNN_BF16 = _onednn_bf16()  # a property of this build and CPU: asked once

# module -> {name: ((data_ptr, version, shape), packed weight)}; weak, so a dropped model frees its copies
_PACKED: weakref.WeakKeyDictionary[nn.Module, dict[str, tuple[tuple, torch.Tensor]]] = weakref.WeakKeyDictionary()


def available() -> bool:
    """Whether this build and CPU have the fused bf16 kernel at all (benchmarks record it)."""
    return _ONEDNN_BF16


def fusable(x: torch.Tensor, linear: nn.Linear) -> bool:
    """Whether `linear(x, ...)` and `linear_gelu(x, ...)` take the oneDNN kernel: bf16 on a CPU oneDNN
    supports, a bias, no gradient, not traced (inductor lowers this op only for frozen weights and fuses the
    eager form itself; ONNX export has no symbolic for it)."""
    if linear.bias is None or not _ONEDNN_BF16 or x.device.type != "cpu":
        return False
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or linear.weight.requires_grad
                                              or linear.bias.requires_grad)
    traced = torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.jit.is_scripting()
    return not needs_grad and not traced and x.dtype == linear.weight.dtype == torch.bfloat16


def packed(owner: nn.Module, name: str, weight: torch.Tensor) -> torch.Tensor:
    """`weight` (out, in), laid out once for oneDNN's GEMM and kept for `owner` under `name`.

    Repacked when the weight is replaced (`cast`, `load_state_dict` into new tensors: a new data pointer) or
    written in place (an optimiser step, `copy_`: a new version)."""
    key = (weight.data_ptr(), weight._version, tuple(weight.shape))
    slots = _PACKED.setdefault(owner, {})
    hit = slots.get(name)
    if hit is None or hit[0] != key:
        hit = slots[name] = (key, torch.ops.mkldnn._reorder_linear_weight(weight.detach()))
    return hit[1]


def linear(x: torch.Tensor, layer: nn.Linear, rows: slice | None = None) -> torch.Tensor:
    """layer(x), or with `rows` the layer's output rows `rows` alone: x (..., d_in) -> (..., d_out).

    Bit-identical to `F.linear` (oneDNN computes both); the packed weight saves the per-call re-layout."""
    weight, bias = layer.weight, layer.bias
    if rows is not None:
        weight, bias = weight[rows], None if bias is None else bias[rows]
    if not fusable(x, layer):
        return F.linear(x, weight, bias)
    name = "weight" if rows is None else f"rows {rows.start}:{rows.stop}"
    return torch.ops.mkldnn._linear_pointwise(x, packed(layer, name, weight), bias, "none", [], "")


def linear_gelu(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """gelu(layer(x)), exact erf: x (..., d_in) -> (..., d_out), fused into one kernel where `fusable`."""
    if fusable(x, layer):
        return torch.ops.mkldnn._linear_pointwise(x, packed(layer, "weight", layer.weight), layer.bias,
                                                  "gelu", [], "none")
    return F.gelu(layer(x))


class PackedLinear(nn.Linear):
    """`nn.Linear` (same parameters and state-dict keys) whose bf16 inference takes the packed oneDNN GEMM."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return linear(x, self)


class GeluMLP(nn.Sequential):
    """`nn.Sequential(nn.Linear, nn.GELU(), nn.Linear)` (same modules, same state-dict keys: `0.weight`, ...)
    whose bf16 inference puts the first layer's bias and GELU inside its GEMM: x (..., d_in) -> (..., d_out)."""

    def __init__(self, d_in: int, hidden: int, d_out: int) -> None:
        super().__init__(nn.Linear(d_in, hidden), nn.GELU(), PackedLinear(hidden, d_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self[2](linear_gelu(x, self[0]))
