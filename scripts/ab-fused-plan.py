#!/usr/bin/env python
"""Issue 25 lever A/B on a trained checkpoint: its default plan (space, H, N, J) from the example frames, with
cape.fused's kernels (`FUSED_DTYPES` as this build and CPU have them) against the eager path (`FUSED_DTYPES`
empty), in alternation in one process; medians, the median per-round ratio and the plans' agreement.

    python scripts/ab-fused-plan.py --checkpoint cape/assets/pusht_pixels.safetensors --dtype fp32 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from cape import PUSHT_CHECKPOINT, fused
from cape.checkpoint import load_model
from cape.images import read_frame
from cape.plan.cem import CEMConfig, model_default_space, plan_images

FRAMES = Path(__file__).resolve().parents[1] / "clients" / "examples"
DEFAULT = fused.FUSED_DTYPES  # what this build and CPU fuse


def timed(model: torch.nn.Module, cfg: CEMConfig, frames: list, on: bool) -> tuple[torch.Tensor, float]:
    fused.FUSED_DTYPES = DEFAULT if on else ()
    t0 = time.perf_counter()
    with torch.no_grad():
        actions, _ = plan_images(model, *frames, cfg, seeds=[0])
    return actions, 1000 * (time.perf_counter() - t0)



def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--checkpoint", type=Path, default=PUSHT_CHECKPOINT)
    p.add_argument("--dtype", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.checkpoint, bf16=args.dtype == "bf16")
    cfg = CEMConfig(space=model_default_space(model.config))
    frames = [read_frame(FRAMES / f"{n}.png")[None] for n in ("frame", "goal")]
    plans = {on: timed(model, cfg, frames, on)[0] for on in (False, True)}  # warm-up, and the plans compared
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(args.rounds):
        for on in (False, True):
            times[on].append(timed(model, cfg, frames, on)[1])
    ratio = statistics.median(a / b for a, b in zip(times[False], times[True], strict=True))
    print(f"{args.checkpoint.name} {args.dtype} space={cfg.space}: eager {statistics.median(times[False]):.1f} ms, "
          f"fused {statistics.median(times[True]):.1f} ms, speed-up {ratio:.2f}, "
          f"max |d action| {float((plans[True] - plans[False]).abs().max()):.2g} (raw)")


if __name__ == "__main__":
    main()
