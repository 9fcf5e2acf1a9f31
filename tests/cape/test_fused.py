"""cape.fused: the oneDNN linear + GELU matches eager, and only runs where it may (bf16 or fp32, CPU, no gradient)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from cape import CapeConfig, CapeModel, fused
from cape.model import Context

needs_onednn = pytest.mark.skipif(not fused.available(), reason="this CPU/build has no oneDNN bf16 linear")
needs_fp32 = pytest.mark.skipif(torch.float32 not in fused.FUSED_DTYPES, reason="this build has no oneDNN linear")


def tiny_bf16() -> CapeModel:
    torch.manual_seed(0)
    return CapeModel(CapeConfig.preset("tiny")).eval().cast(torch.bfloat16)


def random_context(model: CapeModel, batch: int) -> Context:
    return model.context(torch.randint(0, 255, (batch, 16, 16, 3), dtype=torch.uint8))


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


@needs_fp32
def test_fp32_takes_the_kernel_and_matches_eager_to_float_rounding(monkeypatch: pytest.MonkeyPatch) -> None:
    linear, x = layer(torch.float32)
    with torch.no_grad():
        assert fused.fusable(x, linear)
        got, want = fused.linear_gelu(x, linear), F.gelu(linear(x))
        assert torch.allclose(got, want, atol=1e-5, rtol=1e-5)
        monkeypatch.setattr(fused, "FUSED_DTYPES", (torch.bfloat16,))  # fp32 left out: the eager path
        assert not fused.fusable(x, linear)
        assert torch.equal(fused.linear_gelu(x, linear), want)  # bit for bit


def test_gradients_take_the_eager_path() -> None:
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
    model = tiny_bf16()
    with torch.no_grad():
        ctx = random_context(model, 2)
        actions = torch.randn(2, 6, 3, 2)
        got = model.predict(ctx, actions)
        monkeypatch.setattr(fused, "FUSED_DTYPES", ())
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


@needs_onednn
def test_packed_linear_is_bit_identical_to_eager_linear() -> None:
    torch.manual_seed(0)
    layer, x = fused.PackedLinear(64, 96).to(torch.bfloat16), torch.randn(7, 3, 64, dtype=torch.bfloat16)
    with torch.no_grad():
        assert fused.fusable(x, layer)
        assert torch.equal(layer(x), F.linear(x, layer.weight, layer.bias))
        rows = slice(32, 64)
        assert torch.equal(fused.linear(x, layer, rows=rows), F.linear(x, layer.weight[rows], layer.bias[rows]))
    assert fused.PackedLinear(64, 96).state_dict().keys() == nn.Linear(64, 96).state_dict().keys()


@needs_onednn
def test_the_packed_weight_follows_the_weight() -> None:
    torch.manual_seed(0)
    layer, x = fused.PackedLinear(16, 8).to(torch.bfloat16), torch.randn(4, 16, dtype=torch.bfloat16)
    with torch.no_grad():
        before = layer(x)
        layer.weight.mul_(2)  # in place: a new version
        assert torch.equal(layer(x), F.linear(x, layer.weight, layer.bias)) and not torch.equal(layer(x), before)
        layer.weight = nn.Parameter(torch.randn(8, 16, dtype=torch.bfloat16))  # replaced: a new tensor
        assert torch.equal(layer(x), F.linear(x, layer.weight, layer.bias))
        layer.load_state_dict({"weight": torch.zeros(8, 16), "bias": torch.zeros(8)})  # copy_ into the parameter
        assert torch.equal(layer(x), torch.zeros(4, 8, dtype=torch.bfloat16))


def test_a_packed_linear_trains_through_the_eager_path() -> None:
    torch.manual_seed(0)
    layer, x = fused.PackedLinear(16, 8), torch.randn(4, 16)
    with torch.no_grad():
        assert fused.fusable(x, layer) == (torch.float32 in fused.FUSED_DTYPES)
        assert torch.allclose(layer(x), F.linear(x, layer.weight, layer.bias), atol=1e-6, rtol=1e-5)
    layer.to(torch.bfloat16)(x.bfloat16()).float().sum().backward()  # bf16 with gradients: eager, differentiable
    assert layer.weight.grad is not None and layer.weight.grad.abs().sum() > 0


@needs_onednn
def test_bf16_model_predicts_bit_identically_with_packed_weights(monkeypatch: pytest.MonkeyPatch) -> None:
    model = tiny_bf16()
    with torch.no_grad():
        ctx = random_context(model, 2)
        actions = torch.randn(2, 6, 1, 2)  # H = 1 also takes the value rows of qkv alone
        got = model.predict(ctx, actions), model.project(model.encode_state(ctx))
        monkeypatch.setattr(fused, "packed", lambda owner, name, weight: weight)  # oneDNN on the plain weight
        want = model.predict(ctx, actions), model.project(model.encode_state(ctx))
    assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))


@needs_onednn
def test_gelu_mlp_is_the_sequential_it_replaces() -> None:
    torch.manual_seed(0)
    mlp, x = fused.GeluMLP(16, 32, 8), torch.randn(5, 16)
    plain = nn.Sequential(nn.Linear(16, 32), nn.GELU(), nn.Linear(32, 8))
    plain.load_state_dict(mlp.state_dict())  # the same keys and shapes
    with torch.no_grad():
        assert torch.allclose(mlp(x), plain(x), atol=1e-6, rtol=1e-5)  # fp32: to float rounding
        mlp16, plain16 = mlp.to(torch.bfloat16), plain.to(torch.bfloat16)
        got, want = mlp16(x.bfloat16()), plain16(x.bfloat16())
    assert not torch.equal(got, want) and torch.allclose(got.float(), want.float(), atol=0.05, rtol=0.02)


@needs_onednn
def test_the_packed_weight_follows_a_swapped_data_and_freed_weights() -> None:
    torch.manual_seed(0)
    layer, x = fused.PackedLinear(16, 8).to(torch.bfloat16), torch.randn(4, 16, dtype=torch.bfloat16)
    with torch.no_grad():
        layer(x)
        for _ in range(10):  # the same parameter object, new storage each time (what `module.to` does)
            layer.weight.data = torch.randn(8, 16, dtype=torch.bfloat16)
            assert torch.equal(layer(x), F.linear(x, layer.weight, layer.bias))
        for _ in range(10):  # new parameters of the same shape, the old ones freed: their addresses may recur
            layer.weight = nn.Parameter(torch.randn(8, 16, dtype=torch.bfloat16))
            assert torch.equal(layer(x), F.linear(x, layer.weight, layer.bias))


@needs_onednn
def test_inference_mode_weights_and_parametrized_layers_are_used_unpacked() -> None:
    with torch.inference_mode():  # a model built and cast here has weights without a version counter
        model = tiny_bf16()
        ctx = random_context(model, 1)
        assert model.predict(ctx, torch.randn(1, 3, 2, 2)).shape == (1, 3, 2, model.config.d_model)
    layer, x = fused.PackedLinear(16, 8).to(torch.bfloat16), torch.randn(4, 16, dtype=torch.bfloat16)

    class Scale(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.s = nn.Parameter(torch.ones((), dtype=torch.bfloat16))

        def forward(self, w: torch.Tensor) -> torch.Tensor:
            return w * self.s

    torch.nn.utils.parametrize.register_parametrization(layer, "weight", Scale())
    with torch.no_grad():
        for s in (1.0, 2.0, 3.0):
            layer.parametrizations.weight[0].s.fill_(s)
            assert torch.equal(layer(x), F.linear(x, layer.weight, layer.bias))


@needs_onednn
def test_cast_drops_the_packed_copies_and_strided_rows_are_refused() -> None:
    model = tiny_bf16()
    with torch.no_grad():
        model.project(model.encode_state(random_context(model, 1)))
    assert any(m in fused._PACKED for m in model.modules())
    model.cast(torch.float32)
    assert not any(m in fused._PACKED for m in model.modules())
    layer = fused.PackedLinear(8, 8).to(torch.bfloat16)
    with torch.no_grad(), pytest.raises(ValueError, match="unit steps"):
        fused.linear(torch.zeros(2, 8, dtype=torch.bfloat16), layer, rows=slice(0, 8, 2))
