"""cape.fused: the oneDNN linear + GELU matches eager, and only runs where it may (bf16, CPU, no gradient)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cape import CapeConfig, CapeModel, fused

needs_onednn = pytest.mark.skipif(not fused._ONEDNN_BF16, reason="this CPU/build has no oneDNN bf16 linear")


def layer(dtype: torch.dtype) -> tuple[nn.Linear, torch.Tensor]:
    torch.manual_seed(0)
    return nn.Linear(64, 256).to(dtype), torch.randn(3, 5, 64, dtype=dtype)


@needs_onednn
def test_fused_bf16_matches_eager_within_rounding() -> None:
    linear, x = layer(torch.bfloat16)
    with torch.no_grad():
        assert fused.fusable(x, linear)
        got, want = fused.linear_gelu(x, linear), F.gelu(linear(x))
        exact = F.gelu(F.linear(x.float(), linear.weight.float(), linear.bias.float()))
    assert got.shape == (3, 5, 256) and got.dtype == torch.bfloat16
    # one bf16 rounding of the fp32 result, where eager rounds twice (after the GEMM and after GELU)
    assert (got.float() - exact).abs().max() <= (want.float() - exact).abs().max() + 1e-6
    assert torch.allclose(got.float(), want.float(), atol=0.05, rtol=0.02)


def test_fp32_and_gradients_take_the_eager_path() -> None:
    linear, x = layer(torch.float32)
    with torch.no_grad():
        assert not fused.fusable(x, linear)
        assert torch.equal(fused.linear_gelu(x, linear), F.gelu(linear(x)))  # bit for bit
    linear16, x16 = layer(torch.bfloat16)
    assert not fused.fusable(x16, linear16)  # the weights need a gradient: no autograd formula for the kernel
    fused.linear_gelu(x16, linear16).float().sum().backward()
    assert linear16.weight.grad is not None and linear16.weight.grad.abs().sum() > 0


@needs_onednn
def test_a_trainable_bias_alone_takes_the_eager_path() -> None:
    linear, x = layer(torch.bfloat16)
    linear.weight.requires_grad_(False)
    assert not fused.fusable(x, linear)
    fused.linear_gelu(x, linear).float().sum().backward()
    assert linear.bias.grad is not None and linear.bias.grad.abs().sum() > 0


def test_no_bias_takes_the_eager_path() -> None:
    linear = nn.Linear(8, 8, bias=False).to(torch.bfloat16)
    with torch.no_grad():
        assert not fused.fusable(torch.zeros(2, 8, dtype=torch.bfloat16), linear)


@needs_onednn
def test_bf16_model_predicts_as_with_eager_mlp(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    model = CapeModel(CapeConfig.preset("tiny")).eval().cast(torch.bfloat16)
    with torch.no_grad():
        ctx = model.context(torch.randint(0, 255, (2, 16, 16, 3), dtype=torch.uint8))
        actions = torch.randn(2, 6, 3, 2)
        got = model.predict(ctx, actions)
        monkeypatch.setattr(fused, "_ONEDNN_BF16", False)
        want = model.predict(ctx, actions)
    assert not torch.equal(got, want)  # the fused kernel ran
    assert torch.allclose(got.float(), want.float(), atol=0.1, rtol=0.05)


@needs_onednn
def test_a_compiled_bf16_mlp_traces_the_eager_form() -> None:
    linear, x = layer(torch.bfloat16)

    @torch.compile(backend="eager", fullgraph=True)  # dynamo only: what is traced, without inductor's compile
    def traced(x: torch.Tensor) -> torch.Tensor:
        return fused.linear_gelu(x, linear)

    with torch.no_grad():
        assert torch.equal(traced(x), F.gelu(linear(x)))  # inductor cannot lower the oneDNN op unfrozen
