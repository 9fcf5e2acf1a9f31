#!/usr/bin/env python
"""Issue 25's speed bars on this CPU, in one command: the `cape bench plan` runs they need, then each bar's figure
against its limit, on the paired square floor (`x_square_floor_paired`, docs/benchmarks.md).

- With AMX-BF16: the paper preset's plan in the default dtype (`CAPE_DTYPE=auto`), N 300, J 15, at H = 1 and 5,
  <= 1.5x its floor.
- Without it: the paper preset's fp32 plan <= 1.25x its floor at H = 1 and 5.
- Either way: the demo preset's latent-space plan in the default dtype at its horizon (5) <= 2x its floor and
  <= 100 ms.

    python scripts/issue25-bars.py --threads 2 --out runs/issue25-bars        # runs the benches (~10 minutes)
    python scripts/issue25-bars.py --out runs/issue25-bars --reuse             # reads the JSONs a run left there
    python scripts/issue25-bars.py --threads 2 --out runs/issue25-compiled --compile   # as CAPE_COMPILE=1 plans

Pause anything else running (SIGSTOP) first: every figure is a ratio to a matmul timed beside it, but two torch
jobs on two cores slow each other unevenly.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from cape.dtype import choose_dtype, read_cpu_info

PAPER_BAR = {True: 1.5, False: 1.25}  # x its square floor, by whether the CPU has AMX-BF16
DEMO_BAR, DEMO_MS = 2.0, 100.0
DEMO_HORIZON = 5


@dataclass(frozen=True)
class Bar:
    what: str
    figure: float
    limit: float
    unit: str

    @property
    def met(self) -> bool:
        return self.figure <= self.limit


def bench(out: Path, name: str, args: list[str], threads: int) -> dict[str, Any]:
    """`cape bench plan` with `args`, its JSON written to out/name.json (and its table to out/name.txt)."""
    path = out / f"{name}.json"
    # the lockstep rows come only for the lockstep preset: naming one not benchmarked here leaves them out
    cmd = [sys.executable, "-m", "cape.cli", "bench", "plan", *args, "--quick", "--threads", str(threads),
           "--lockstep-preset", "tiny", "--lockstep-horizons", "1", "--json", str(path)]
    with (out / f"{name}.txt").open("w") as log:
        subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
    return json.loads(path.read_text())


def row(data: dict[str, Any], dtype: str, horizon: int) -> dict[str, Any]:
    """The plan row of `dtype` at `horizon`, or a SystemExit naming what the JSON holds instead."""
    for r in data["plan"]:
        if r["dtype"] == dtype and r["horizon"] == horizon:
            return r
    held = [(r["dtype"], r["horizon"]) for r in data["plan"]]
    raise SystemExit(f"no {dtype} H = {horizon} row in the bench JSON (it holds {held}); run without --reuse")


def bars(paper: dict[str, Any], demo: dict[str, Any], amx: bool, default: str) -> list[Bar]:
    """Each bar's figure against its limit, from the two bench runs' JSONs."""
    dtype = default if amx else "fp32"
    out = [Bar(f"paper, {dtype}, H = {h}: x its floor", row(paper, dtype, h)["x_square_floor_paired"],
               PAPER_BAR[amx], "x") for h in (1, 5)]
    cell = row(demo, default, DEMO_HORIZON)
    return [*out, Bar(f"demo latent, {default}, H = {DEMO_HORIZON}: x its floor", cell["x_square_floor_paired"],
                      DEMO_BAR, "x"),
            Bar(f"demo latent, {default}, H = {DEMO_HORIZON}: ms a plan", cell["cached_ms"], DEMO_MS, "ms")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", maxsplit=1)[0])
    p.add_argument("--out", type=Path, required=True, help="folder for the bench JSONs and tables, and bars.json")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reuse", action="store_true", help="read paper.json and demo_latent.json from --out")
    p.add_argument("--compile", action="store_true", help="the benches' --compile: plans as CAPE_COMPILE=1 runs them")
    args = p.parse_args()
    cpu = read_cpu_info()
    amx, default = "amx_bf16" in cpu.flags, choose_dtype("auto", "cpu", cpu.flags).dtype
    args.out.mkdir(parents=True, exist_ok=True)
    if args.reuse:
        paper, demo = (json.loads((args.out / f"{n}.json").read_text()) for n in ("paper", "demo_latent"))
    else:
        dtypes, compiled = sorted({default, "fp32"}), ["--compile"] if args.compile else []
        paper = bench(args.out, "paper", ["--preset", "paper", "--horizons", "1", "5", "--dtypes", *dtypes,
                                          *compiled], args.threads)
        demo = bench(args.out, "demo_latent", ["--preset", "demo", "--horizons", str(DEMO_HORIZON), "--dtypes",
                                               default, "--space", "latent", *compiled], args.threads)
    found, compiled_run = bars(paper, demo, amx, default), demo["options"].get("compile", False)
    print(f"{cpu.model}: AMX-BF16 {'yes' if amx else 'no'}, default dtype {default}"
          f"{', compiled (CAPE_COMPILE=1)' if compiled_run else ''}")
    for b in found:
        print(f"  {b.what:44s} {b.figure:9.2f} {b.unit:2s} (bar <= {b.limit:g})  {'met' if b.met else 'NOT met'}")
    (args.out / "bars.json").write_text(json.dumps({"cpu": cpu.summary(), "amx_bf16": amx, "default_dtype": default,
                                                    "compiled": compiled_run,
                                                    "bars": [asdict(b) | {"met": b.met} for b in found]}, indent=2))


if __name__ == "__main__":
    main()
