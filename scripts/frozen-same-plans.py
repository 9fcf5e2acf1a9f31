"""Issue 25: does inductor's freezing change what CAPE_COMPILE plans?

The bundled PushT model (or --checkpoint) in bf16 plans the README's example frame and goal in the latent space,
the space CAPE_COMPILE compiles, through `compile_predictor` twice: with freezing (its default), and with
`freezing=False` (the weights as graph inputs, as before session 24). Each of --seeds seeds prints whether the two
plans are bit-identical, and the largest differences of the actions and of the per-iteration best costs.

    PYTHONPATH=. python scripts/frozen-same-plans.py --seeds 3 --threads 2
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch
from ab_common import FRAMES

import cape.compiled
from cape import PUSHT_CHECKPOINT
from cape.checkpoint import load_model
from cape.images import read_frame
from cape.plan import cem


def compiled_plans(checkpoint: Path, freezing: bool, seeds: int) -> list[tuple[torch.Tensor, Any]]:
    """The latent plans of seeds 0 .. seeds - 1 with the predictor compiled, frozen or not."""
    model = load_model(checkpoint, bf16=True)
    cfg = cem.CEMConfig(space="latent")
    frame, goal = (read_frame(FRAMES / f"{n}.png")[None] for n in ("frame", "goal"))
    with torch.no_grad():
        ctx, target = model.context(frame), cem.goal_tokens(model, model.context(goal), "latent")
        cape.compiled.compile_predictor(model, freezing).allow(1, cfg.samples, cfg.horizon)
        return [cem.plan(model, ctx, target, cfg, seeds=[s]) for s in range(seeds)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--checkpoint", type=Path, default=PUSHT_CHECKPOINT)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    frozen = compiled_plans(args.checkpoint, True, args.seeds)
    plain = compiled_plans(args.checkpoint, False, args.seeds)  # after: the flag is the process's (cape.compiled)
    for seed, ((a, a_info), (b, b_info)) in enumerate(zip(frozen, plain, strict=True)):
        print(f"seed {seed}: identical {torch.equal(a, b)}, max |action difference| {(a - b).abs().max():.3g}, "
              f"max |best cost difference| {(a_info.costs - b_info.costs).abs().max():.3g}")


if __name__ == "__main__":
    main()
