"""The transformer blocks (cape.blocks): the decoder's written-out causal self-attention against the fused kernel,
eager and as inductor traces it."""

import pytest
import torch

from cape.blocks import ActionSelfAttention, SelfAttention


@pytest.mark.parametrize("length", [1, 2, 6])
def test_action_self_attention_equals_the_fused_causal_kernel(length):
    torch.manual_seed(0)
    fused = SelfAttention(32, 4, causal=True)
    explicit = ActionSelfAttention(32, 4)
    explicit.load_state_dict(fused.state_dict())  # same parameters, same checkpoint keys
    x = torch.randn(50, length, 32)
    with torch.no_grad():
        reference = fused(x)
        torch.testing.assert_close(explicit(x), reference, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(explicit.last(x), reference[:, -1:], atol=1e-5, rtol=1e-5)


def test_one_query_shortcut_in_bf16():
    """With one token, `single` skips the scores; in bf16 too it matches the fused kernel's softmax(1) * v."""
    torch.manual_seed(0)
    fused = SelfAttention(64, 4, causal=True).to(torch.bfloat16)
    explicit = ActionSelfAttention(64, 4).to(torch.bfloat16)
    explicit.load_state_dict(fused.state_dict())
    x = torch.randn(300, 3, 64).to(torch.bfloat16)[:, 1:2]  # one token, and not contiguous
    with torch.no_grad():
        reference = fused(x)
        for out in (explicit(x), explicit.last(x)):
            assert out.dtype == torch.bfloat16
            torch.testing.assert_close(out, reference, atol=1e-2, rtol=1e-2)  # bf16: ~3 significant digits


@pytest.mark.parametrize("length", [2, 6])
def test_the_form_inductor_traces_equals_the_fused_causal_kernel(length, inductor_cache):
    """Under torch.compile the scores and the weighted values are broadcast products and sums, not matmuls."""
    torch.manual_seed(0)
    fused = SelfAttention(32, 4, causal=True)
    explicit = ActionSelfAttention(32, 4)
    explicit.load_state_dict(fused.state_dict())
    x = torch.randn(50, length, 32)
    traced = torch.compile(lambda x: (explicit(x), explicit.last(x)), dynamic=False)
    with torch.no_grad():
        reference = fused(x)
        full, last = traced(x)
    torch.testing.assert_close(full, reference, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(last, reference[:, -1:], atol=1e-5, rtol=1e-5)


def test_an_export_keeps_the_matmuls():
    """torch.export (the ONNX engines' path) traces the eager form: ONNX runtimes get MatMuls, not broadcast sums."""
    explicit = ActionSelfAttention(32, 4).eval()
    graph = torch.export.export(explicit, (torch.randn(8, 5, 32),)).graph
    ops = {str(n.target) for n in graph.nodes if n.op == "call_function"}
    assert any("bmm" in op or "matmul" in op for op in ops), ops
    assert not any("sum" in op for op in ops), ops
