"""The goal-convergent contrastive objective (paper Section 3.2): symmetric InfoNCE with cosine similarity.

For anchor u1_i the positive is u2_i. Negatives:
  * temporal neighbours — u2_j of other samples of the same group (other targets of the same episode);
  * random states — u2_j of samples of other groups (other episodes);
  * swapped actions — s2_j: branch 2's context of sample j with the actions of another sample of its group;
  * optionally hard negatives — h_j: target frame j re-rendered with only its block turned or moved.
The symmetric term swaps the roles of the branches. Pairs that share a target frame are masked out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class LossConfig:
    temperature: float = 0.07
    swap_negatives: bool = True  # False: the "no swapped-action negatives" ablation

    def __post_init__(self) -> None:
        if not 0.0 < self.temperature <= 10.0:
            raise ValueError(f"temperature={self.temperature}: must be in (0, 10]")


@dataclass
class LossOutput:
    loss: torch.Tensor  # scalar
    accuracy: torch.Tensor  # scalar: share of anchors whose positive scores highest


def goal_convergent_loss(u1: torch.Tensor, u2: torch.Tensor, target: torch.Tensor, cfg: LossConfig,
                         swap1: torch.Tensor | None = None, swap2: torch.Tensor | None = None,
                         swap_valid: torch.Tensor | None = None, hard: torch.Tensor | None = None) -> LossOutput:
    """u1, u2: (B, p) unit vectors of the two branches; target: (B,) target frame ids.

    swap1, swap2: (B, p) swapped-action predictions from branch 1's / 2's context; swap_valid: (2, B) bool,
    False where the branch has no actions to swap (offset H) or the swap equals the original.
    hard: (B, p) hard-negative state tokens; every one is a negative for every anchor.
    """
    B = u1.shape[0]
    same_target = target[:, None] == target[None, :]
    off_diag = same_target & ~torch.eye(B, dtype=torch.bool, device=u1.device)
    terms, hits = [], []
    for anchor, positive, swap, valid in ((u1, u2, swap2, None if swap_valid is None else swap_valid[1]),
                                          (u2, u1, swap1, None if swap_valid is None else swap_valid[0])):
        logits = (anchor @ positive.T / cfg.temperature).masked_fill(off_diag, float("-inf"))
        if cfg.swap_negatives and swap is not None:
            swap_logits = anchor @ swap.T / cfg.temperature  # (B, B): every swapped prediction is a negative
            if valid is not None:
                swap_logits = swap_logits.masked_fill(~valid[None, :], float("-inf"))
            logits = torch.cat([logits, swap_logits], dim=1)
        if hard is not None and len(hard):
            logits = torch.cat([logits, anchor @ hard.T / cfg.temperature], dim=1)
        labels = torch.arange(B, device=u1.device)
        terms.append(F.cross_entropy(logits, labels))
        hits.append((logits.argmax(dim=1) == labels).float().mean())
    return LossOutput(loss=(terms[0] + terms[1]) / 2, accuracy=(hits[0] + hits[1]) / 2)


def state_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Auxiliary state regression: pred, target (M, F) standardised features; mask (M,) bool; weight (M,)
    row weights -> scalar MSE.

    Per-feature (weighted) mean over the kept rows, then the mean over features, so a feature with few
    distinct values (an angle's sin/cos) weighs as much as the others.
    """
    err = (pred.float() - target.float()) ** 2
    w = torch.ones(len(err), device=err.device) if weight is None else weight.float()
    if mask is not None:
        err, w = err[mask], w[mask]
    if not err.numel():
        return pred.sum() * 0.0
    return ((err * w[:, None]).sum(dim=0) / w.sum()).mean()


def dynamics_loss(head: torch.nn.Module, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The state dynamics head's rollout loss: pred (B, H, S) the head's own rollout, target (B, H, S) the
    states after each action -> scalar mean squared error, in the head's frame's units (`head.errors`)."""
    return (head.errors(pred, target) ** 2).mean()


def inverse_loss(pred: torch.Tensor, target: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """The inverse head's loss: pred, target (B, H, A) normalised actions, steps (B,) how many of them lead to
    the goal -> scalar squared error per action (summed over A), averaged over the first `steps` rows only."""
    mask = (torch.arange(pred.shape[1], device=pred.device)[None] < steps[:, None]).to(pred.dtype)  # (B, H)
    return (((pred - target) ** 2).sum(-1) * mask).sum() / mask.sum()


def recon_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Frame reconstruction: pred, target (M, C, S, S) normalised pixels (and maps); mask (M,) bool rows kept; weight
    (M, 1, S, S) per-pixel weights -> scalar: each frame's (weighted) mean squared error, averaged."""
    err = ((pred.float() - target.float()) ** 2).mean(1, keepdim=True)  # (M, 1, S, S)
    w = torch.ones_like(err) if weight is None else weight.float()
    per = (err * w).flatten(1).sum(1) / w.flatten(1).sum(1)  # (M,)
    if mask is not None:
        per = per[mask]
    return per.mean() if per.numel() else pred.sum() * 0.0
