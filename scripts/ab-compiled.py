"""Issue 25 lever 1 A/B, alternating: the CEM plan with `CapeModel.predict_final` eager and compiled by inductor
(default mode, `dynamic=False`, as CAPE_COMPILE does), one plan of each in turn for --rounds rounds, so the VM's
drifting speed slows both alike (scripts/ab-compile.py times eager, then compiled). The first compiled plan,
which compiles, is the untimed warm-up.

    PYTHONPATH=. python scripts/ab-compiled.py --cells paper:projected:bf16:1 paper:projected:bf16:5 \\
        demo:latent:bf16:5 --rounds 9 --threads 2
"""

from __future__ import annotations

import torch
from ab_common import run_cells

from cape.model import CapeModel

EAGER = CapeModel.predict_final
COMPILED = torch.compile(EAGER, dynamic=False)


def use(compiled: bool) -> None:
    CapeModel.predict_final = COMPILED if compiled else EAGER  # type: ignore[method-assign]


def main() -> None:
    run_cells(__doc__, use, ("eager", "compiled"), {"mode": "default"})


if __name__ == "__main__":
    main()
