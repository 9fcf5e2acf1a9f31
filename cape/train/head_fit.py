"""What fitting a small head on a frozen model shares (`cape fit-dynamics`, `cape fit-inverse`): the
optimisation loop, its schedule and what the checkpoint records of the fit."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import Any, Protocol

import numpy as np
import torch

from cape.data.format import Dataset
from cape.errors import CapeInputError
from cape.model import CapeModel

__all__ = ["HeadFit", "best_row", "check_datasets", "fit_schedule", "fit_summary", "optimise_head"]


class HeadFit(Protocol):
    """The knobs of a head's fit that the loop reads (each fit's config dataclass has them)."""

    steps: int
    lr: float
    weight_decay: float
    val_every: int
    seed: int


def check_datasets(model: CapeModel, datasets: Sequence[Dataset]) -> None:
    """CapeInputError unless there is a dataset and every one has the model's action width."""
    if not datasets:
        raise CapeInputError("no dataset given", "data")
    for ds in datasets:
        if ds.action_dim != model.config.action_dim:
            raise CapeInputError(f"{ds.path} has {ds.action_dim}-D actions, the model {model.config.action_dim}-D",
                                 "data")


def optimise_head(head: torch.nn.Module, batch_loss: Callable[[np.random.Generator], torch.Tensor],
                  validate: Callable[[], dict[str, float]], cfg: HeadFit) -> list[dict]:
    """AdamW over `cfg.steps` steps of `batch_loss(rng)` (rng seeded with `cfg.seed`), warm-up then cosine; every
    `cfg.val_every` steps and at the last, one log row: the step, the batch loss, `validate()`, the seconds.

    The head ends with the weights of the row with the lowest `val_loss`, so a head that overfits late (a wide
    one: docs/evaluation.md, Session 16) keeps its best validated state instead of its last."""
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.AdamW(head.parameters(), cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: fit_schedule(i, cfg.steps))
    log, t0 = [], time.perf_counter()
    kept: dict[str, torch.Tensor] = {}
    head.train()
    for step in range(1, cfg.steps + 1):
        loss = batch_loss(rng)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % cfg.val_every == 0 or step == cfg.steps:
            log.append({"step": step, "loss": loss.item(), **validate(), "seconds": time.perf_counter() - t0})
            print("  ".join(f"{k} {v:.4g}" for k, v in log[-1].items()), file=sys.stderr)
            if best_row(log) is log[-1]:
                kept = {k: t.detach().clone() for k, t in head.state_dict().items()}
    head.load_state_dict(kept)
    head.eval()
    return log


def best_row(log: list[dict]) -> dict:
    """The log row whose weights the head keeps: the first lowest finite `val_loss`, else the last row."""
    finite = [r for r in log if math.isfinite(r["val_loss"])]
    return min(finite, key=lambda r: r["val_loss"]) if finite else (log[-1] if log else {})


def fit_schedule(step: int, steps: int) -> float:
    """Linear warm-up over the first 5 % of the steps, then a cosine decay to 0."""
    warmup = max(1, steps // 20)
    return min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(step, steps) / steps))


def fit_summary(cfg: Any, log: list[dict], data: Sequence[str]) -> dict:
    """What the checkpoint's metadata records of a head's fit (`cfg`: its frozen config dataclass)."""
    return {"data": list(data), "config": asdict(cfg), "final": log[-1] if log else {}, "kept": best_row(log)}
