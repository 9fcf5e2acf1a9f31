"""cape.train.head_fit: the shared loop keeps the head's best validated weights, not its last."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cape.train.head_fit import best_row, fit_summary, optimise_head


@dataclass(frozen=True)
class Fit:
    steps: int = 6
    lr: float = 0.1
    weight_decay: float = 0.0
    val_every: int = 1
    seed: int = 0


def test_the_head_ends_with_the_weights_of_its_lowest_validation_loss() -> None:
    head = torch.nn.Linear(1, 1, bias=False)
    seen: list[float] = []
    scores = iter([3.0, 1.0, 2.0, 5.0, 4.0, 6.0])  # lowest after step 2

    def validate() -> dict[str, float]:
        seen.append(float(head.weight.detach()))
        return {"val_loss": next(scores)}

    def batch_loss(rng: np.random.Generator) -> torch.Tensor:
        return (head.weight - 10.0).pow(2).sum()  # every step moves the weight

    log = optimise_head(head, batch_loss, validate, Fit())
    assert len(set(seen)) == 6 and float(head.weight.detach()) == seen[1]
    assert best_row(log)["step"] == 2 and fit_summary(Fit(), log, ["d"])["kept"]["step"] == 2
    assert not head.training


def test_non_finite_validation_rows_are_never_kept() -> None:
    rows = [{"step": 1, "val_loss": float("nan")}, {"step": 2, "val_loss": 2.0}, {"step": 3, "val_loss": 1.0}]
    assert best_row(rows)["step"] == 3
    assert best_row([{"step": 1, "val_loss": float("nan")}, {"step": 2, "val_loss": float("inf")}])["step"] == 2
    head = torch.nn.Linear(1, 1, bias=False)
    seen: list[float] = []
    scores = iter([float("nan"), 4.0, 5.0])

    def validate() -> dict[str, float]:
        seen.append(float(head.weight.detach()))
        return {"val_loss": next(scores)}

    optimise_head(head, lambda rng: (head.weight - 10.0).pow(2).sum(), validate, Fit(steps=3))
    assert float(head.weight.detach()) == seen[1]  # the first finite row, not the NaN one
