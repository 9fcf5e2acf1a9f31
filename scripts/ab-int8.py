"""Issue 25 lever A/B: int8 on AMX for the decoder MLP, against fp32 and bf16, one process.

The MLP of a preset's decoder block (Linear d -> 4d, GELU, Linear 4d -> d) on the 1,500 query rows of an
N 300, H 5 plan, timed in fp32, bf16 and with `torch.ao.quantization.quantize_dynamic` (qint8 weights,
activations quantised per call) on each quantised engine this build has; the error is the largest
|difference| from fp32.

    python scripts/ab-int8.py --threads 2
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from ab_common import finish
from torch import nn

WIDTHS = {"paper": 384, "demo": 128}


def median_ms(fn: Callable[[], torch.Tensor], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def cell(preset: str, repeats: int) -> dict[str, object]:
    d = WIDTHS[preset]
    torch.manual_seed(0)
    mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d)).eval()
    x = torch.randn(1500, d)
    bf16 = copy.deepcopy(mlp).to(torch.bfloat16)
    row: dict[str, object] = {"preset": preset}
    with torch.no_grad():
        ref = mlp(x)
        row["fp32_ms"] = median_ms(lambda: mlp(x), repeats)
        row["bf16_ms"] = median_ms(lambda: bf16(x.bfloat16()), repeats)
        row["bf16_err"] = float((bf16(x.bfloat16()).float() - ref).abs().max())
        for engine in ("x86", "onednn"):
            if engine not in torch.backends.quantized.supported_engines:
                continue
            torch.backends.quantized.engine = engine
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.ao's deprecation notice (torchao is not a dependency)
                q = torch.ao.quantization.quantize_dynamic(mlp, {nn.Linear}, dtype=torch.qint8)
            row[f"int8_{engine}_ms"] = median_ms(lambda q=q: q(x), repeats)
            row[f"int8_{engine}_err"] = float((q(x) - ref).abs().max())
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="+", default=list(WIDTHS), choices=list(WIDTHS))
    p.add_argument("--repeats", type=int, default=21)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rows = [cell(preset, args.repeats) for preset in args.presets]
    finish(args, rows)


if __name__ == "__main__":
    main()
