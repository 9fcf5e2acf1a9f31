"""Fused CPU kernels for inference (issue 25): a linear layer's bias and GELU inside its GEMM.

PyTorch's eager `F.gelu(linear(x))` on CPU makes three passes over the (rows, 4 d) output: addmm copies the
broadcast bias into it, the GEMM accumulates onto it, and GELU reads and writes it again, in bf16 through a
slow elementwise kernel. oneDNN's linear with a post-op (`torch.ops.mkldnn._linear_pointwise`, the kernel
inductor emits for the same pattern) applies bias and exact-erf GELU to the fp32 accumulators before the one
bf16 store. In bf16 on AMX that halves the decoder MLP's time (docs/benchmarks.md, "Lever 2"); in fp32 the
GEMM is the cost and fusing gains nothing, so fp32 keeps the eager path and its bit-exact results.

The kernel has no autograd formula, so anything that needs a gradient takes the eager path too, and so does a
graph torch.compile traces (inductor fuses the same pattern on its own).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["available", "fusable", "linear_gelu"]


def _onednn_bf16() -> bool:
    ops = torch.ops.mkldnn
    return (torch.backends.mkldnn.is_available() and hasattr(ops, "_linear_pointwise")
            and bool(ops._is_mkldnn_bf16_supported()))


_ONEDNN_BF16 = _onednn_bf16()  # a property of this build and CPU: asked once


def available() -> bool:
    """Whether this build and CPU have the fused bf16 kernel at all (benchmarks record it)."""
    return _ONEDNN_BF16


def fusable(x: torch.Tensor, linear: nn.Linear) -> bool:
    """Whether `linear_gelu(x, linear)` takes the fused kernel: bf16 on a CPU oneDNN supports, no gradient,
    not traced (inductor lowers this op only for frozen weights and fuses the eager form itself; ONNX export
    has no symbolic for it)."""
    if linear.bias is None or not _ONEDNN_BF16 or x.device.type != "cpu":
        return False
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or linear.weight.requires_grad
                                              or linear.bias.requires_grad)
    traced = torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.jit.is_scripting()
    return not needs_grad and not traced and x.dtype == linear.weight.dtype == torch.bfloat16


def linear_gelu(x: torch.Tensor, linear: nn.Linear) -> torch.Tensor:
    """gelu(linear(x)), exact erf: x (..., d_in) -> (..., d_out), fused into one kernel where `fusable`."""
    if fusable(x, linear):
        return torch.ops.mkldnn._linear_pointwise(x, linear.weight, linear.bias, "gelu", [], "none")
    return F.gelu(linear(x))
