"""The training forward pass: both branches and their swapped-action twins, as one nn.Module for DDP."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from cape.model import CapeModel


@dataclass
class BranchInputs:
    """Everything `BranchForward` needs; B samples, two branches each."""

    context: torch.Tensor  # (2B, h, w, 3) uint8 frames, or (2B, T, e) float cached encoder features
    actions: torch.Tensor  # (2, B, H, A) normalised, branch actions left-aligned, zero-padded
    lengths: torch.Tensor  # (2, B) int64: actions in each branch (0 = empty-action state)
    swapped: torch.Tensor  # (2, B, H, A) another same-group sample's actions at the same offsets
    swap_valid: torch.Tensor  # (2, B) bool
    # (K, h, w, 3) uint8 extra negatives: target frames re-rendered with the block perturbed (cape.data.negatives)
    # or frames mined from other episodes (cape/train/mined_negatives.py)
    hard: torch.Tensor | None = None


def shift_actions(window: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """window: (B, H, A), offsets: (B,) in [0, H] -> window[b, k:] left-aligned, zero-padded (B, H, A); lengths."""
    B, H, A = window.shape
    idx = torch.arange(H)[None] + offsets[:, None]  # (B, H)
    keep = idx < H
    out = torch.gather(window, 1, idx.clamp(max=H - 1)[..., None].expand(B, H, A)) * keep[..., None]
    return out, H - offsets


def swap_partner(group: torch.Tensor) -> torch.Tensor:
    """(B,) group ids, groups contiguous and equal-sized -> index of the next sample of the same group."""
    B = group.shape[0]
    size = int((group == group[0]).sum())
    pos = torch.arange(B)
    return (pos // size) * size + (pos % size + 1) % size


def branch_inputs(context: torch.Tensor, window: torch.Tensor, offsets: torch.Tensor,
                  group: torch.Tensor) -> BranchInputs:
    """window: (B, H, A) normalised; offsets: (2, B); group: (B,)."""
    partner = swap_partner(group)
    acts, lens, swaps = [], [], []
    for k in offsets:
        a, n = shift_actions(window, k)
        s, _ = shift_actions(window[partner], k)
        acts.append(a)
        lens.append(n)
        swaps.append(s)
    actions, swapped, lengths = torch.stack(acts), torch.stack(swaps), torch.stack(lens)
    differs = (actions - swapped).abs().flatten(2).amax(dim=2) > 1e-6
    return BranchInputs(context, actions, lengths, swapped, (lengths > 0) & differs)


class BranchForward(nn.Module):
    """(inputs) -> (u, swap, state, z, hard, tokens), a tuple so DDP sees the tensors:

    u (2, B, p): the projected final prediction (or state) of each branch; swap (2, B, p): the same for
    the swapped-action twins; state (2B, d): empty-action state tokens of the branch contexts, branch-major;
    z (2B, H, d): the predicted tokens after each of the branch's actions (for the state loss);
    hard (K, p): the projected state tokens of the hard-negative frames, or (0, p) without them;
    tokens (2B, T, d): the branch contexts' tokens c_t (for the patch decoder).
    """

    def __init__(self, model: CapeModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: BranchInputs) -> tuple[torch.Tensor, ...]:
        m = self.model
        ctx = m.context(x.context) if x.context.dtype == torch.uint8 else m.context_from_features(x.context)
        two, B, H, A = x.actions.shape
        lengths = x.lengths.reshape(two * B)
        state = m.encode_state(ctx)  # (2B, d)
        z = m.predict(ctx, x.actions.reshape(two * B, H, A))
        u = self._final(z, lengths, state)
        s = self._final(m.predict(ctx, x.swapped.reshape(two * B, H, A)), lengths, state)
        hard = m.project(m.encode_state(m.context(x.hard))) if x.hard is not None else u.new_zeros(0, m.config.proj_dim)
        return m.project(u).view(two, B, -1), m.project(s).view(two, B, -1), state, z, hard, ctx.tokens

    @staticmethod
    def _final(z: torch.Tensor, lengths: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """z: (M, H, d) -> the prediction after each branch's last action, or its state if it has none."""
        last = z[torch.arange(z.shape[0]), (lengths - 1).clamp(min=0)]
        return torch.where((lengths > 0)[:, None], last, state)
