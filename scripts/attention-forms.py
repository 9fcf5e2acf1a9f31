"""Other forms of the decoder's two attentions, timed in alternation against the model's (issue 25, session 22).

- `self`: the core of the H-token causal self-attention (scores, mask, softmax, weighted values) on a qkv
  output of (N, H, 3 d): the model's two batched matmuls against einsum, broadcast-multiply-and-sum (in the
  dtype and in fp32), the same two matmuls in fp32, and SDPA with `is_causal`.
- `cross`: `CrossAttention` on (1, N H, d) queries and cached K/V, against the attention written out (one
  batched matmul for the scores, softmax, one for the values) and the form with its projections absorbed
  into the cached keys and values (scores = x (W_q K^T) + b_q K^T, out = softmax(...) (V W_o^T) + b_o): two GEMMs,
  no attention kernel, h T columns wide.

Each form's median ms over the rounds, and its max |difference| from the model's form in fp32:

    PYTHONPATH=. python scripts/attention-forms.py --threads 2
    PYTHONPATH=. python scripts/attention-forms.py --d 384 --heads 8 --keys 257 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from ab_common import written_out

from cape.blocks import CrossAttention

Form = Callable[[torch.Tensor], torch.Tensor]


def self_forms(n: int, h: int, heads: int) -> dict[str, Form]:
    """Forms of the causal core: qkv (n, h, 3 d) -> (n, h, d)."""
    future = torch.ones(h, h, dtype=torch.bool).triu(1)

    def split(t: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return t.view(n, h, 3, heads, -1).permute(2, 0, 3, 1, 4).unbind(0)  # each (n, heads, h, hd)

    def matmuls(t: torch.Tensor) -> torch.Tensor:
        q, k, v = split(t)
        att = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)
        return (att.masked_fill(future, float("-inf")).softmax(-1) @ v).transpose(1, 2).reshape(n, h, -1)

    def broadcast(t: torch.Tensor) -> torch.Tensor:
        q, k, v = t.view(n, h, 3, heads, -1).unbind(2)  # each (n, h, heads, hd)
        s = (q.unsqueeze(2) * k.unsqueeze(1)).sum(-1) * q.shape[-1] ** -0.5  # (n, hq, hk, heads)
        p = s.masked_fill(future[:, :, None], float("-inf")).softmax(2)
        return (p.unsqueeze(-1) * v.unsqueeze(1)).sum(2).reshape(n, h, -1)

    def einsum(t: torch.Tensor) -> torch.Tensor:
        q, k, v = t.view(n, h, 3, heads, -1).unbind(2)
        p = (torch.einsum("mihd,mjhd->mhij", q, k) * q.shape[-1] ** -0.5).masked_fill(future, float("-inf"))
        return torch.einsum("mhij,mjhd->mihd", p.softmax(-1), v).reshape(n, h, -1)

    def sdpa(t: torch.Tensor) -> torch.Tensor:
        y = torch.nn.functional.scaled_dot_product_attention(*split(t), is_causal=True)
        return y.transpose(1, 2).reshape(n, h, -1)

    return {"model (two batched matmuls)": matmuls, "einsum": einsum, "broadcast multiply + sum": broadcast,
            "broadcast multiply + sum, fp32": lambda t: broadcast(t.float()).to(t.dtype),
            "two batched matmuls, fp32": lambda t: matmuls(t.float()).to(t.dtype), "SDPA, causal": sdpa}


def absorbed(m: CrossAttention, tokens: torch.Tensor) -> Form:
    """`m(x, m.kv(tokens))` with W_q folded into the keys and W_o into the values: x (1, M, d) -> (1, M, d)."""
    _, T, d = tokens.shape
    h = m.heads
    k, v = m.kv(tokens)  # (1, h, T, hd)
    scale = (d // h) ** -0.5
    w_q, b_q = m.q.weight.view(h, d // h, d), m.q.bias.view(h, d // h)
    keys = torch.einsum("hed,bhte->bdht", w_q, k).reshape(1, d, h * T) * scale
    bias = torch.einsum("he,bhte->bht", b_q, k).reshape(1, 1, h * T) * scale
    values = torch.einsum("bhte,dhe->bhtd", v, m.proj.weight.view(d, h, d // h)).reshape(1, h * T, d)

    def form(x: torch.Tensor) -> torch.Tensor:
        p = torch.baddbmm(bias, x, keys).view(1, x.shape[1], h, T).softmax(-1)
        return torch.baddbmm(m.proj.bias, p.view(1, x.shape[1], h * T), values)

    return form


def cross_forms(d: int, heads: int, keys: int, dtype: torch.dtype) -> tuple[dict[str, Form], Form]:
    """(forms in `dtype`, the model's form in fp32) of cross-attention over `keys` cached tokens."""
    m = CrossAttention(d, heads).requires_grad_(False)
    tokens = torch.randn(1, keys, d)
    m32 = CrossAttention(d, heads).requires_grad_(False)
    m32.load_state_dict(m.state_dict())  # the fp32 reference, before `m` is cast
    kv32 = m32.kv(tokens)
    m = m.to(dtype)
    kv, tok = m.kv(tokens.to(dtype)), tokens.to(dtype)
    forms = {"model (SDPA)": lambda x: m(x, kv), "written out": lambda x: written_out(m, x, kv),
             "projections absorbed": absorbed(m, tok)}
    return forms, lambda x: m32(x, kv32)


def alternate(forms: dict[str, Form], x: torch.Tensor, rounds: int) -> dict[str, float]:
    """Median ms of each form, one call of each in turn per round, after a warm-up call of each."""
    times: dict[str, list[float]] = {name: [] for name in forms}
    for form in forms.values():
        form(x)
    for _ in range(rounds):
        for name, form in forms.items():
            start = time.perf_counter()
            form(x)
            times[name].append(1000 * (time.perf_counter() - start))
    return {name: statistics.median(ts) for name, ts in times.items()}


def report(title: str, forms: dict[str, Form], ref: Form, x: torch.Tensor, rounds: int) -> None:
    print(title)
    ms = alternate(forms, x, rounds)
    exact = ref(x.float()).float()
    for name, form in forms.items():
        print(f"  {name:32s} {ms[name]:8.3f} ms   max |diff| {(form(x).float() - exact).abs().max().item():.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--d", type=int, default=128)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--keys", type=int, default=64, help="context tokens (demo: 8 x 8; paper: 257)")
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--horizon", type=int, default=5)
    ap.add_argument("--dtype", choices=("bf16", "fp32"), default="bf16")
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dtype = torch.bfloat16 if args.dtype == "bf16" else torch.float32
    n, h = args.samples, args.horizon
    forms = self_forms(n, h, args.heads)
    qkv = torch.randn(n, h, 3 * args.d).to(dtype)
    report(f"self-attention core, qkv ({n}, {h}, {3 * args.d}) {args.dtype}", forms,
           lambda t: forms["model (two batched matmuls)"](t.float()), qkv, args.rounds)
    cross, ref = cross_forms(args.d, args.heads, args.keys, dtype)
    x = torch.randn(1, n * h, args.d).to(dtype)
    report(f"cross-attention, queries (1, {n * h}, {args.d}) over {args.keys} keys {args.dtype}", cross, ref, x,
           args.rounds)


if __name__ == "__main__":
    main()
