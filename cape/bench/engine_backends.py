"""The predictor's forward on CPU inference engines, for `cape bench engines` (issue 16, part 3).

Each engine turns `CapeModel.predict_final` against one context's cached cross-attention K/V into a function
of the candidates alone: normalised (1, N, H, A) fp32 -> z_hat_{t+H} (1, N, d) fp32. N is dynamic (CEM costs
`samples` candidates per iteration, then one for the final mean); H and the K/V shapes are fixed per build.
The K/V go in as graph inputs, bound once per context, so an exported graph does not bake one image in.

Engines (ENGINES), each given the same thread count:

- eager: the model itself, in the row's dtype (bf16 weights via `CapeModel.cast`, as CAPE_DTYPE=bf16).
- openvino: `openvino.convert_model` of the fp32 module (no ONNX file), compiled with an explicit
  INFERENCE_PRECISION_HINT (OpenVINO defaults to bf16 on AMX CPUs, which would compare bf16 with fp32).
- openvino-compile: `torch.compile(backend="openvino")` of the same module, same OpenVINO config, one static
  graph per N (its dynamic-shape path falls back to inductor, see `_openvino_compile`).
- onnxruntime / onnxruntime-legacy: `torch.onnx.export` (dynamo exporter / TorchScript exporter) of the
  module in the row's dtype, run by ONNX Runtime's CPU provider. ORT has no precision hint: a bf16 row
  is a bf16 graph, which its CPU kernels may not implement (the row then records the error).

The packages come from the `engines` extra (pyproject.toml); they are imported only when an engine is built.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cape.dtype import TORCH_DTYPES
from cape.model import CapeModel, Context

__all__ = ["ENGINES", "EngineTarget", "FinalStep", "Forward", "openvino_config"]

# Normalised candidates (1, N, H, A) fp32 -> predicted final-step latents (1, N, d) fp32.
Forward = Callable[[torch.Tensor], torch.Tensor]
OV_PRECISION = {"fp32": "f32", "bf16": "bf16"}  # INFERENCE_PRECISION_HINT per row dtype
MAX_CANDIDATES = 1 << 16  # the dynamic N's upper bound for torch.export


class FinalStep(nn.Module):
    """`CapeModel.decode_final` as a function of tensors (exporters take no Context): the forward without the
    input checks, whose data-dependent `isfinite(...).all()` cannot be traced.

    kv: per decoder layer k, v flattened, fp32 (cast here to the weights' dtype); output fp32.
    """

    def __init__(self, model: CapeModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, actions: torch.Tensor, kv: list[torch.Tensor]) -> torch.Tensor:
        kv = [t.to(self.model.dtype) for t in kv]
        ctx = Context(kv[0], list(zip(kv[0::2], kv[1::2], strict=True)))  # K/V given: tokens only give B
        return self.model.decode_final(ctx, actions).float()


@dataclass(frozen=True)
class EngineTarget:
    """What an engine is built for: the fp32 model (engines with a precision hint), the row's-dtype model
    (eager, ONNX), one context of that model, the horizon H, the row's dtype and the thread count."""

    fp32: CapeModel
    model: CapeModel
    ctx: Context
    horizon: int
    dtype: str
    threads: int

    def __post_init__(self) -> None:
        if self.dtype not in TORCH_DTYPES:
            raise ValueError(f"EngineTarget.dtype {self.dtype!r}: must be one of {', '.join(TORCH_DTYPES)}")
        if not 1 <= self.horizon <= self.model.config.horizon:
            raise ValueError(f"EngineTarget.horizon {self.horizon}: must be in [1, {self.model.config.horizon}]")
        if self.threads < 1 or self.ctx.kv is None or self.ctx.batch != 1:
            raise ValueError(f"EngineTarget needs threads >= 1 (got {self.threads}) and a cached context of "
                             "one image (Context.kv set, batch 1)")

    def kv(self) -> list[torch.Tensor]:
        """The context's K/V as fp32 graph inputs (bf16 values upcast exactly)."""
        return [t.float().contiguous() for pair in self.ctx.kv or () for t in pair]

    def example(self, samples: int = 8) -> torch.Tensor:
        return torch.zeros(1, samples, self.horizon, self.model.config.action_dim)


def openvino_config(target: EngineTarget) -> dict[str, Any]:
    """Explicit precision and threads, one stream, no pinning (torch does not pin either)."""
    return {"INFERENCE_PRECISION_HINT": OV_PRECISION[target.dtype], "INFERENCE_NUM_THREADS": target.threads,
            "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY", "ENABLE_CPU_PINNING": False}


# --- engines ---------------------------------------------------------------------------------------------


def _eager(target: EngineTarget) -> Forward:
    model, ctx = target.model, target.ctx
    return lambda cand: model.predict_final(ctx, cand)


def _openvino(target: EngineTarget) -> Forward:
    import openvino as ov

    kv = target.kv()
    shapes = [ov.PartialShape([1, -1, target.horizon, target.fp32.config.action_dim])]
    shapes += [ov.PartialShape(list(t.shape)) for t in kv]
    ov_model = ov.convert_model(FinalStep(target.fp32).eval(), example_input=(target.example(), kv), input=shapes)
    request = ov.Core().compile_model(ov_model, "CPU", openvino_config(target)).create_infer_request()
    for i, t in enumerate(kv, start=1):  # bound once (copied: `kv` dies with this frame), reused by every call
        request.set_input_tensor(i, ov.Tensor(t.numpy(), shared_memory=False))

    def forward(cand: torch.Tensor) -> torch.Tensor:
        request.set_input_tensor(0, ov.Tensor(cand.contiguous().numpy(), shared_memory=True))
        request.infer()
        return torch.from_numpy(request.get_output_tensor(0).data.copy())

    return forward


def _openvino_compile(target: EngineTarget) -> Forward:
    """dynamic=False: one OpenVINO graph per N (CEM uses two). With dynamic=True (openvino 2026.5, torch 2.13)
    the backend's make_fx fails ("vr must not be None for symbol s22") and it silently runs inductor instead,
    so every new N is checked to have compiled an OpenVINO graph."""
    import openvino.torch  # noqa: F401  (registers the "openvino" torch.compile backend)
    from openvino.frontend.pytorch.torchdynamo import execute as ov_execute

    kv, seen = target.kv(), set()
    options = {"device": "CPU", "config": openvino_config(target)}
    compiled = torch.compile(FinalStep(target.fp32).eval(), backend="openvino", dynamic=False, options=options)

    def forward(cand: torch.Tensor) -> torch.Tensor:
        graphs = len(ov_execute.compiled_cache)
        z = compiled(cand, kv).clone()  # the backend returns views of OpenVINO's reused output buffer
        if cand.shape[1] not in seen:
            seen.add(cand.shape[1])
            if len(ov_execute.compiled_cache) == graphs:
                raise RuntimeError(f"torch.compile(backend='openvino') compiled no OpenVINO graph for N = "
                                   f"{cand.shape[1]}: it fell back to inductor (see its debug log)")
        return z

    return forward


def _onnx_file(target: EngineTarget, dynamo: bool, folder: Path) -> Path:
    """Export FinalStep of the row's-dtype model with a dynamic N; inputs actions, k0, v0, k1, ..."""
    path = folder / "final_step.onnx"
    kv = target.kv()
    names = ["actions"] + [f"{kind}{i}" for i in range(len(kv) // 2) for kind in ("k", "v")]
    if dynamo:
        n = torch.export.Dim("N", min=1, max=MAX_CANDIDATES)
        dynamic: dict[str, Any] = {"dynamic_shapes": ({1: n}, [None] * len(kv))}
    else:
        dynamic = {"dynamic_axes": {"actions": {1: "N"}, "z": {1: "N"}}}
    torch.onnx.export(FinalStep(target.model).eval(), (target.example(), kv), str(path), dynamo=dynamo,
                      input_names=names, output_names=["z"], external_data=False, **dynamic)
    return path


def _onnxruntime(target: EngineTarget, dynamo: bool) -> Forward:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = target.threads, 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    with tempfile.TemporaryDirectory(prefix="cape-onnx-") as folder:
        path = _onnx_file(target, dynamo, Path(folder))
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    feed = dict(zip(names[1:], (t.numpy() for t in target.kv()), strict=True))

    def forward(cand: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(session.run(None, {names[0]: cand.contiguous().numpy(), **feed})[0])

    return forward


# name -> builder; `cape bench engines --engines` picks from these (eager is always the reference)
ENGINES: dict[str, Callable[[EngineTarget], Forward]] = {
    "eager": _eager,
    "openvino": _openvino,
    "openvino-compile": _openvino_compile,
    "onnxruntime": lambda target: _onnxruntime(target, dynamo=True),
    "onnxruntime-legacy": lambda target: _onnxruntime(target, dynamo=False),
}
