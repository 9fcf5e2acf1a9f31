"""Issue 25, lever 1 in the server: what CAPE_COMPILE costs at start and gives per plan, through the worker's own
loading (`service.loading.load_engine`, then the default latent plan through `Engine.run`), each arm in a new
process so no in-memory cache is shared:

- eager: CAPE_COMPILE off;
- cold: CAPE_COMPILE=1 with an empty TORCHINDUCTOR_CACHE_DIR (a fresh machine or container);
- warm: the same again, with the cache the cold start filled (every later start).

    PYTHONPATH=. python scripts/compile-start.py --checkpoint cape/assets/pusht_pixels.safetensors --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child(args: argparse.Namespace) -> None:
    import numpy as np
    import torch
    from cape_client.images import image_b64
    from cape_client.wire import PlanRequest

    from service.app import load_settings_checkpoint
    from service.jobs import PlanJob
    from service.loading import load_engine
    from service.settings import Settings

    s = Settings(checkpoint=args.checkpoint, compile=args.compile, threads=args.threads, dtype=args.dtype)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    engine = load_engine("default", s, load_settings_checkpoint, s.dtype_choice.dtype == "bf16")
    load_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    frames = [image_b64(rng.integers(0, 255, (96, 96, 3), dtype=np.uint8)) for _ in range(2)]
    request = PlanRequest(image=frames[0], goal=frames[1], seed=0, planner="cem", space="latent")
    ms = []
    with torch.inference_mode():
        for _ in range(args.repeats + 1):
            t = time.perf_counter()
            plan = engine.run([PlanJob.build(request, engine.model.config, s)])[0]
            ms.append(1000 * (time.perf_counter() - t))
    print(json.dumps({"load_s": load_s, "plan_ms": statistics.median(ms[1:]), "plan": plan.plan}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default="cape/assets/pusht_pixels.safetensors")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--dtype", default="bf16", choices=["fp32", "bf16"])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--compile", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return
    cache = tempfile.mkdtemp(prefix="cape-inductor-")
    rows = {}
    for arm, flag in (("eager", []), ("cold", ["--compile"]), ("warm", ["--compile"]), ("eager again", [])):
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache, "CAPE_THREADS": str(args.threads)}
        cmd = [sys.executable, __file__, "--child", "--checkpoint", args.checkpoint, "--threads", str(args.threads),
               "--dtype", args.dtype, "--repeats", str(args.repeats), *flag]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout.strip().splitlines()
        rows[arm] = json.loads(out[-1])
        row = rows[arm]
        print(f"{arm:12s} start {row['load_s']:6.1f} s   latent plan {row['plan_ms']:7.1f} ms", flush=True)
    diff = max(abs(a - b) for fast, slow in zip(rows["warm"]["plan"], rows["eager"]["plan"], strict=True)
               for a, b in zip(fast, slow, strict=True))
    print(f"max |plan difference| compiled vs eager: {diff:.4f} (raw action units)")
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args), "rows": rows, "max_plan_diff": diff},
                                        indent=1, default=str))


if __name__ == "__main__":
    main()
