"""Fused CPU kernels for inference (issue 25): oneDNN's linear, its weights packed once, with its bias and GELU
inside the GEMM.

PyTorch's eager `F.gelu(linear(x))` on CPU makes three passes over the (rows, 4 d) output: addmm copies the
broadcast bias into it, the GEMM accumulates onto it, and GELU reads and writes it again, in bf16 through a
slow elementwise kernel. oneDNN's linear with a post-op (`torch.ops.mkldnn._linear_pointwise`, the kernel
inductor emits for the same pattern) applies bias and exact-erf GELU to the fp32 accumulators before the one
store. Eager GEMMs also re-lay the weight out on every call; `packed` does that once per weight
(`torch.ops.mkldnn._reorder_linear_weight`, what inductor's freezing does) and keeps it beside the module until
the weight changes. In bf16 on AMX that halves the decoder MLP's time (docs/benchmarks.md, "Lever 2" and
"Lever 3"). In fp32 the results match eager's to float reassociation (~1e-6), not bit for bit.

The kernel has no autograd formula, so anything that needs a gradient takes the eager path, and so does a
graph torch.compile traces (inductor fuses the same pattern on its own).
"""

from __future__ import annotations

import weakref
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils import parametrize

__all__ = ["FUSED_DTYPES", "GeluMLP", "PackedLinear", "available", "forget", "fusable", "linear", "linear_gelu"]


def _onednn_dtypes() -> tuple[torch.dtype, ...]:
    """The dtypes whose CPU linears take oneDNN's packed GEMM in this build and on this CPU: fp32 wherever the
    kernel exists, bf16 where oneDNN also has bf16 (AMX-BF16 or AVX512-BF16)."""
    ops = torch.ops.mkldnn
    if not (torch.backends.mkldnn.is_available() and hasattr(ops, "_linear_pointwise")
            and hasattr(ops, "_reorder_linear_weight")):
        return ()
    return (torch.float32, torch.bfloat16) if ops._is_mkldnn_bf16_supported() else (torch.float32,)


# A property of this build and CPU, asked once. fp32 joined bf16 in session 21: on a 2-core AMD EPYC without AMX,
# eager fp32 GEMMs ran the paper's MLP shapes 1.5-2x slower than oneDNN's packed ones (docs/benchmarks.md,
# "Session 21"). Benchmarks and tests set it to () to time or check the eager path.
FUSED_DTYPES: tuple[torch.dtype, ...] = _onednn_dtypes()
_BF16 = torch.bfloat16 in FUSED_DTYPES


class _Packed(NamedTuple):
    source: torch.Tensor  # what it was packed from, held: no other weight can take its address meanwhile
    version: int
    weight: torch.Tensor  # oneDNN's layout of it


# module -> {name: its packed weights}; weak, so a dropped model frees its copies
_PACKED: weakref.WeakKeyDictionary[nn.Module, dict[str, _Packed]] = weakref.WeakKeyDictionary()


def available() -> bool:
    """Whether this build and CPU have the fused bf16 kernel at all (benchmarks record it)."""
    return _BF16


def fusable(x: torch.Tensor, layer: nn.Linear) -> bool:
    """Whether `linear(x, layer)` and `linear_gelu(x, layer)` take the oneDNN kernel: a CPU tensor of a dtype of
    `FUSED_DTYPES`, a bias, no gradient, not traced (inductor lowers this op only for frozen weights and fuses
    the eager form itself; ONNX export has no symbolic for it)."""
    if layer.bias is None or x.device.type != "cpu":
        return False
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or layer.weight.requires_grad
                                              or layer.bias.requires_grad)
    traced = torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.jit.is_scripting()
    return not needs_grad and not traced and x.dtype == layer.weight.dtype and x.dtype in FUSED_DTYPES


def packed(owner: nn.Module, name: str, weight: torch.Tensor) -> torch.Tensor:
    """`weight` (out, in), laid out once for oneDNN's GEMM and kept for `owner` under `name`.

    Laid out again when the weight is another tensor (`cast`, `load_state_dict(assign=True)`) or was written in
    place through autograd's view of it (an optimiser step, `copy_`, `load_state_dict`: a new version). Writes
    through `.data` bump no version and are not seen. Weights that carry no version (made under
    `torch.inference_mode`) and parametrized ones (a new tensor at each access) are used as they are, unpacked;
    oneDNN gives the same result either way."""
    if weight.is_inference() or parametrize.is_parametrized(owner):
        return weight
    slots = _PACKED.setdefault(owner, {})
    hit = slots.get(name)
    if hit is None or not _same(hit.source, weight) or hit.version != weight._version:
        source = weight.detach()  # the storage itself, even if the parameter's `.data` is swapped later
        hit = slots[name] = _Packed(source, weight._version, torch.ops.mkldnn._reorder_linear_weight(source))
    return hit.weight


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The same elements of the same storage (a slice taken again: `qkv.weight[2 d:]`); `a` is held, so no
    other tensor can have its address."""
    return (a.data_ptr(), a.shape, a.stride(), a.dtype) == (b.data_ptr(), b.shape, b.stride(), b.dtype)


def forget(module: nn.Module) -> None:
    """Drop the packed copies of `module` and its submodules (`CapeModel.cast`: the old weights are freed)."""
    for m in module.modules():
        _PACKED.pop(m, None)


def _onednn(x: torch.Tensor, owner: nn.Module, name: str, weight: torch.Tensor, bias: torch.Tensor,
            post_op: str) -> torch.Tensor:
    """oneDNN's linear on the packed `weight`, with `post_op` ("none" or exact-erf "gelu") on its accumulators."""
    algorithm = "none" if post_op == "gelu" else ""
    return torch.ops.mkldnn._linear_pointwise(x, packed(owner, name, weight), bias, post_op, [], algorithm)


def linear(x: torch.Tensor, layer: nn.Linear, rows: slice | None = None) -> torch.Tensor:
    """layer(x): x (..., d_in) -> (..., d_out), or with `rows` (unit step) only those output rows:
    (..., len(rows)). Bit-identical to `F.linear` (oneDNN computes both); the packed weight saves the
    per-call re-layout."""
    weight, bias = layer.weight, layer.bias
    if rows is not None:
        if rows.step not in (None, 1):
            raise ValueError(f"rows={rows}: only unit steps are packed (the slice names the cached copy)")
        weight, bias = weight[rows], None if bias is None else bias[rows]
    if not fusable(x, layer):
        return F.linear(x, weight, bias)
    return _onednn(x, layer, "weight" if rows is None else f"rows {rows.start}:{rows.stop}", weight, bias, "none")


def linear_gelu(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """gelu(layer(x)), exact erf: x (..., d_in) -> (..., d_out), fused into one kernel where `fusable`."""
    if fusable(x, layer):
        return _onednn(x, layer, "weight", layer.weight, layer.bias, "gelu")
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
