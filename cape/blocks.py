"""The transformer blocks the CAPE model (cape.model) is built from: the context encoder's self-attention block
and the decoder's block of causal action self-attention, cross-attention to the context and MLP; all pre-norm.

Shapes: M sequences (B images x N candidates), L tokens each, d width, T context tokens, h heads.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cape.config import CapeConfig
from cape.fused import PackedLinear, linear, linear_gelu

__all__ = ["KV", "MLP", "ActionSelfAttention", "ContextBlock", "CrossAttention", "DecoderBlock", "SelfAttention"]

KV = tuple[torch.Tensor, torch.Tensor]  # one decoder layer's cross-attention keys and values (B, h, T, hd)


class MLP(nn.Module):
    def __init__(self, d: int, ratio: int, dropout: float) -> None:
        super().__init__()
        self.fc = nn.Linear(d, ratio * d)
        self.proj = PackedLinear(ratio * d, d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.proj(linear_gelu(x, self.fc)))


class SelfAttention(nn.Module):
    def __init__(self, d: int, heads: int, causal: bool) -> None:
        super().__init__()
        self.heads, self.causal = heads, causal
        self.qkv = PackedLinear(d, 3 * d)
        self.proj = PackedLinear(d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (M, L, d) -> (M, L, d)."""
        q, k, v = self.heads_qkv(x)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal and x.shape[1] > 1)  # (M, h, L, hd)
        return self.merge(y)

    def heads_qkv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x: (M, L, d) -> q, k, v, each (M, heads, L, head_dim)."""
        M, L, d = x.shape
        q, k, v = self.qkv(x).view(M, L, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return q, k, v

    def merge(self, y: torch.Tensor) -> torch.Tensor:
        """y: (M, heads, L, head_dim) -> the output projection of the heads side by side (M, L, d)."""
        M, h, L, hd = y.shape
        return self.proj(y.transpose(1, 2).reshape(M, L, h * hd))


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, future: torch.Tensor | None) -> torch.Tensor:
    """softmax(q k^T / sqrt(hd), `future` (Lq, L) masked out) v: q (M, h, Lq, hd), k, v (M, h, L, hd) ->
    (M, h, Lq, hd), for a few tokens.

    Eager and exported, two batched matmuls. Traced by torch.compile (inductor), products broadcast over the tokens
    and summed instead, which it fuses with the mask and softmax into a few loops of its own, where two batched
    matmuls stay two calls of M * h problems of 5 x 5: compiled plans at the demo's width 1.09-1.36x faster in
    bf16, 1.02-1.06x in fp32 (docs/benchmarks.md, "Session 24"). In eager the same form is slower than the
    matmuls."""
    traced = torch.compiler.is_compiling() and not torch.compiler.is_exporting()  # ONNX keeps its MatMuls
    return (_attend_broadcast if traced else _attend_matmuls)(q, k, v, future)


def _attend_matmuls(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, future: torch.Tensor | None) -> torch.Tensor:
    att = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)  # (M, h, Lq, L)
    return _weights(att, future) @ v


def _attend_broadcast(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, future: torch.Tensor | None) -> torch.Tensor:
    att = ((q * q.shape[-1] ** -0.5)[:, :, :, None] * k[:, :, None]).sum(-1)  # (M, h, Lq, L)
    return (_weights(att, future)[..., None] * v[:, :, None]).sum(-2)


def _weights(att: torch.Tensor, future: torch.Tensor | None) -> torch.Tensor:
    """Scores (M, h, Lq, L) -> attention weights, `future` (Lq, L) masked out."""
    return (att if future is None else att.masked_fill(future, float("-inf"))).softmax(-1)


class ActionSelfAttention(SelfAttention):
    """Causal self-attention over one candidate's H + 1 action queries, written out as two small matmuls.

    With L <= 6 tokens per candidate and N * B candidates, the fused CPU kernel's per-problem overhead
    dominates; the explicit form is ~20 % faster per predict in bf16 (docs/benchmarks.md). Same parameters
    and (up to rounding) the same result as `SelfAttention(causal=True)`.
    """

    attend = staticmethod(_attend)  # the core; a subclass may swap it (scripts/ab-attend-compiled.py)

    def __init__(self, d: int, heads: int) -> None:
        super().__init__(d, heads, causal=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (M, L, d) -> (M, L, d)."""
        if x.shape[1] == 1:
            return self.single(x)
        q, k, v = self.heads_qkv(x)
        L = x.shape[1]
        return self.merge(self.attend(q, k, v, torch.ones(L, L, dtype=torch.bool, device=x.device).triu(1)))

    def last(self, x: torch.Tensor) -> torch.Tensor:
        """x: (M, L, d) -> the last query's output only (M, 1, d); it sees every key, so no mask."""
        if x.shape[1] == 1:
            return self.single(x)
        q, k, v = self.heads_qkv(x)
        return self.merge(self.attend(q[:, :, -1:], k, v, None))

    def single(self, x: torch.Tensor) -> torch.Tensor:
        """x: (M, 1, d) -> (M, 1, d). One query and one key: its softmax weight is 1, so the output is the
        projected value, and q, k are not computed. Exact, and it skips a bf16 batched matmul of
        1 x 1 products that costs ~220 us per call on CPU (docs/benchmarks.md): H = 1 plans, goal encoding.
        """
        d = x.shape[-1]
        return self.proj(linear(x, self.qkv, rows=slice(2 * d, 3 * d)))  # v: heads side by side


class CrossAttention(nn.Module):
    """Queries attend to the context tokens; keys/values can be computed once per image (`kv`)."""

    def __init__(self, d: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = PackedLinear(d, d)
        self.kv_proj = nn.Linear(d, 2 * d)
        self.proj = PackedLinear(d, d)

    def kv(self, tokens: torch.Tensor) -> KV:
        """tokens: (B, T, d) -> keys, values (B, heads, T, head_dim)."""
        B, T, d = tokens.shape
        k, v = self.kv_proj(tokens).view(B, T, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: torch.Tensor, kv: KV) -> torch.Tensor:
        """x: (B, M, d) queries, kv: (B, heads, T, hd) -> (B, M, d).

        With shared K/V, the N candidates of one image are folded into the query length M = N * H.
        """
        B, M, d = x.shape
        q = self.q(x).view(B, M, self.heads, d // self.heads).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, *kv)  # (B, h, M, hd)
        return self.proj(y.transpose(1, 2).reshape(B, M, d))


class ContextBlock(nn.Module):
    """Pre-norm self-attention block of the visual context encoder enc_ctx."""

    def __init__(self, cfg: CapeConfig) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.d_model), nn.LayerNorm(cfg.d_model)
        self.attn = SelfAttention(cfg.d_model, cfg.n_heads, causal=False)
        self.mlp = MLP(cfg.d_model, cfg.mlp_ratio, cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class DecoderBlock(nn.Module):
    """Causal self-attention over the action queries, cross-attention to c_t, MLP; all pre-norm."""

    def __init__(self, cfg: CapeConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = ActionSelfAttention(d, cfg.n_heads)
        self.cross_attn = CrossAttention(d, cfg.n_heads)
        self.mlp = MLP(d, cfg.mlp_ratio, cfg.dropout)

    def forward(self, x: torch.Tensor, tokens: torch.Tensor, kv: KV | None) -> torch.Tensor:
        """x: (B * N, L, d) queries of B images with N candidates each; tokens: c_t (B, T, d); kv: this layer's
        cached keys and values (B, h, T, hd), or None to compute them from `tokens` per candidate -> (B * N, L, d)."""
        x = x + self.self_attn(self.ln1(x))
        x = x + self._cross(self.ln2(x), tokens, kv)
        return x + self.mlp(self.ln3(x))

    def forward_last(self, x: torch.Tensor, tokens: torch.Tensor, kv: KV | None) -> torch.Tensor:
        """x: (B * N, L, d) -> the last query's output only (B * N, 1, d), as `forward(...)[:, -1:]`."""
        x = x[:, -1:] + self.self_attn.last(self.ln1(x))
        x = x + self._cross(self.ln2(x), tokens, kv)
        return x + self.mlp(self.ln3(x))

    def _cross(self, x: torch.Tensor, tokens: torch.Tensor, kv: KV | None) -> torch.Tensor:
        BN, L, d = x.shape
        B = tokens.shape[0]
        if kv is not None:  # shared K/V: fold candidates into the query length
            return self.cross_attn(x.reshape(B, (BN // B) * L, d), kv).reshape(BN, L, d)
        repeated = tokens.repeat_interleave(BN // B, dim=0)  # naive: (B * N, T, d)
        return self.cross_attn(x, self.cross_attn.kv(repeated))
