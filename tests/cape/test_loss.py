"""goal_convergent_loss against InfoNCE written out by hand on tiny cases."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from cape.loss import LossConfig, goal_convergent_loss, state_loss

TAU = 0.07


def unit(rows: list[list[float]]) -> torch.Tensor:
    return F.normalize(torch.tensor(rows, dtype=torch.float64), dim=1)


U1 = unit([[1.0, 0.2, 0.0], [0.1, 1.0, 0.3], [0.0, 0.4, 1.0]])
U2 = unit([[0.9, 0.1, 0.2], [0.3, 0.8, 0.1], [0.2, 0.1, 0.9]])
S1 = unit([[0.5, 0.5, 0.1], [0.7, -0.2, 0.4], [0.1, 0.9, 0.2]])  # swapped-action predictions, branch-1 context
S2 = unit([[0.6, 0.1, 0.5], [-0.1, 0.9, 0.6], [0.4, 0.4, 0.4]])
VALID = torch.tensor([[True, True, False], [True, False, True]])  # (2, B): branch, sample


def dot(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum())


def infonce_by_hand(anchor: torch.Tensor, positive: torch.Tensor, swap: torch.Tensor | None,
                    valid: list[bool], masked: set[tuple[int, int]]) -> float:
    """mean_i of -s(a_i, p_i)/tau + log(sum over the positive and every kept negative of exp(s/tau))."""
    total = 0.0
    for i in range(len(anchor)):
        terms = [dot(anchor[i], positive[j]) / TAU for j in range(len(positive)) if (i, j) not in masked]
        if swap is not None:
            terms += [dot(anchor[i], swap[j]) / TAU for j in range(len(swap)) if valid[j]]
        top = max(terms)
        total += -dot(anchor[i], positive[i]) / TAU + top + math.log(sum(math.exp(t - top) for t in terms))
    return total / len(anchor)


def test_matches_hand_computed_value() -> None:
    target = torch.tensor([10, 11, 12])
    out = goal_convergent_loss(U1, U2, target, LossConfig(TAU), S1, S2, VALID)
    # anchor branch 1: negatives u2_j (temporal neighbours / other episodes) and branch 2's swapped predictions
    term1 = infonce_by_hand(U1, U2, S2, VALID[1].tolist(), masked=set())
    term2 = infonce_by_hand(U2, U1, S1, VALID[0].tolist(), masked=set())
    assert out.loss.item() == pytest.approx((term1 + term2) / 2, rel=1e-10)


def test_hand_value_with_literal_numbers() -> None:
    """B = 2, no swaps, orthogonal-ish vectors: the InfoNCE in closed form."""
    u1 = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    u2 = torch.tensor([[0.6, 0.8], [0.0, 1.0]], dtype=torch.float64)
    out = goal_convergent_loss(u1, u2, torch.tensor([0, 1]), LossConfig(0.5))
    # rows of u1 @ u2.T: [0.6, 0], [0.8, 1]; rows of u2 @ u1.T: [0.6, 0.8], [0, 1]
    ce = [-0.6 / 0.5 + math.log(math.exp(1.2) + 1), -2 + math.log(math.exp(1.6) + math.exp(2)),
          -1.2 + math.log(math.exp(1.2) + math.exp(1.6)), -2 + math.log(1 + math.exp(2))]
    assert out.loss.item() == pytest.approx((ce[0] + ce[1]) / 4 + (ce[2] + ce[3]) / 4, rel=1e-12)
    assert out.accuracy.item() == pytest.approx(0.75)  # only u2_0 prefers u1_1 (0.8) over its positive (0.6)


def test_removing_swap_negatives_changes_the_loss() -> None:
    target = torch.tensor([0, 1, 2])
    with_swaps = goal_convergent_loss(U1, U2, target, LossConfig(TAU), S1, S2, VALID).loss
    ablated = goal_convergent_loss(U1, U2, target, LossConfig(TAU, swap_negatives=False), S1, S2, VALID).loss
    no_swaps_given = goal_convergent_loss(U1, U2, target, LossConfig(TAU)).loss
    assert ablated.item() == pytest.approx(no_swaps_given.item(), rel=1e-12)
    assert with_swaps.item() > ablated.item() + 1e-3  # extra negatives can only raise the InfoNCE
    hand = (infonce_by_hand(U1, U2, None, [], set()) + infonce_by_hand(U2, U1, None, [], set())) / 2
    assert ablated.item() == pytest.approx(hand, rel=1e-10)


def test_invalid_swaps_are_ignored() -> None:
    target = torch.tensor([0, 1, 2])
    none_valid = torch.zeros(2, 3, dtype=torch.bool)
    out = goal_convergent_loss(U1, U2, target, LossConfig(TAU), S1, S2, none_valid)
    ablated = goal_convergent_loss(U1, U2, target, LossConfig(TAU, swap_negatives=False))
    assert out.loss.item() == pytest.approx(ablated.loss.item(), rel=1e-12)


def test_same_target_pairs_are_masked() -> None:
    """Samples 0 and 1 converge on the same frame: neither is the other's negative."""
    target = torch.tensor([7, 7, 9])
    out = goal_convergent_loss(U1, U2, target, LossConfig(TAU), S1, S2, VALID)
    masked = {(0, 1), (1, 0)}
    hand = (infonce_by_hand(U1, U2, S2, VALID[1].tolist(), masked)
            + infonce_by_hand(U2, U1, S1, VALID[0].tolist(), masked)) / 2
    assert out.loss.item() == pytest.approx(hand, rel=1e-10)
    unmasked = goal_convergent_loss(U1, U2, torch.tensor([7, 8, 9]), LossConfig(TAU), S1, S2, VALID)
    assert out.loss.item() < unmasked.loss.item()
    # u2_1 made anchor u1_0's best match: masked, it still cannot count against sample 0
    u2 = U2.clone()
    u2[1] = U1[0]
    out2 = goal_convergent_loss(U1, u2, target, LossConfig(TAU), S1, S2, VALID)
    hand2 = (infonce_by_hand(U1, u2, S2, VALID[1].tolist(), masked)
             + infonce_by_hand(u2, U1, S1, VALID[0].tolist(), masked)) / 2
    assert out2.loss.item() == pytest.approx(hand2, rel=1e-10)


def test_accuracy_one_for_identical_positives_orthogonal_negatives() -> None:
    eye = torch.eye(6, dtype=torch.float64)
    u, swaps = eye[:3], eye[3:]
    out = goal_convergent_loss(u, u.clone(), torch.tensor([0, 1, 2]), LossConfig(TAU), swaps, swaps,
                               torch.ones(2, 3, dtype=torch.bool))
    assert out.accuracy.item() == 1.0
    # each row: positive logit 1/tau, five negatives at 0
    assert out.loss.item() == pytest.approx(math.log(1 + 5 * math.exp(-1 / TAU)), rel=1e-9)


def test_symmetric_in_the_branches() -> None:
    target = torch.tensor([0, 1, 2])
    a = goal_convergent_loss(U1, U2, target, LossConfig(TAU), S1, S2, VALID).loss
    b = goal_convergent_loss(U2, U1, target, LossConfig(TAU), S2, S1, VALID.flip(0)).loss
    assert a.item() == pytest.approx(b.item(), rel=1e-12)


def test_gradients_flow_and_bad_temperature() -> None:
    u1, u2 = U1.clone().requires_grad_(), U2.clone().requires_grad_()
    goal_convergent_loss(u1, u2, torch.tensor([0, 1, 2]), LossConfig(TAU), S1, S2, VALID).loss.backward()
    assert u1.grad is not None and u1.grad.abs().sum() > 0 and u2.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="temperature"):
        LossConfig(0.0)


def test_hard_negatives_are_extra_negatives_for_both_branches() -> None:
    """With hard negatives h_j, each anchor's softmax gains the columns a_i . h_j / tau, in both directions."""
    hard = unit([[0.8, 0.3, 0.1], [0.2, 0.9, 0.2], [0.1, 0.3, 0.95]])
    cfg = LossConfig(TAU, swap_negatives=False)
    target = torch.arange(3)
    out = goal_convergent_loss(U1, U2, target, cfg, hard=hard)
    # the hard rows join each softmax as extra columns, never the label
    by_hand = (infonce_by_hand(U1, torch.cat([U2, hard]), None, [], set())
               + infonce_by_hand(U2, torch.cat([U1, hard]), None, [], set())) / 2
    assert float(out.loss) == pytest.approx(by_hand, rel=1e-9)
    plain = goal_convergent_loss(U1, U2, target, cfg)
    assert float(out.loss) > float(plain.loss)  # more negatives, never a lower loss
    empty = goal_convergent_loss(U1, U2, target, cfg, hard=hard[:0])
    assert float(empty.loss) == pytest.approx(float(plain.loss))


def test_state_loss_masks_rows_and_weighs_features_alike() -> None:
    pred = torch.tensor([[1.0, 0.0], [3.0, 2.0], [9.0, 9.0]])
    target = torch.zeros(3, 2)
    mask = torch.tensor([True, True, False])
    assert float(state_loss(pred, target, mask)) == pytest.approx(((1 + 9) / 2 + (0 + 4) / 2) / 2)
    assert float(state_loss(pred, target, torch.zeros(3, dtype=torch.bool))) == 0.0


def test_state_loss_row_weights() -> None:
    pred, target = torch.tensor([[1.0], [3.0]]), torch.zeros(2, 1)
    assert float(state_loss(pred, target, weight=torch.tensor([1.0, 1.0]))) == pytest.approx(5.0)
    assert float(state_loss(pred, target, weight=torch.tensor([3.0, 1.0]))) == pytest.approx((3 + 9) / 4)
    mask = torch.tensor([False, True])
    assert float(state_loss(pred, target, mask, torch.tensor([100.0, 1.0]))) == pytest.approx(9.0)
