"""`cape eval retrieval`: future-state retrieval (paper Appendix C, docs/design.md §6).

Query: the prediction from (o_t, a_{t:t+h-1}); keys: the empty-action state tokens of every frame of a
pool of held-out episodes (paper: 10 episodes, ~420 frames; here 10 generated episodes of 41 frames);
the query's own frame is removed from the pool, for CAPE and the zero-action baseline alike.

    cape eval retrieval --checkpoint runs/demo/model.safetensors --episodes 20 --png retrieval.png
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from cape.atomic import write_json
from cape.checkpoint import load_model
from cape.cli.common import add_common_args, held_out
from cape.eval.retrieval import (
    RetrievalHits,
    pool,
    query_starts,
    retrieval_eval,
    save_retrieval_png,
    top_matches,
)
from cape.model import CapeModel

KS = (1, 5, 10)
METHODS = {"cape": "CAPE", "zero_action": "zero-action"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("retrieval", help="Hit@1/5/10 at h = 1, 3, 5: CAPE vs the zero-action baseline")
    add_common_args(p, episodes=20)
    p.add_argument("--steps", type=int, default=40, help="model steps per generated episode (41 frames)")
    p.add_argument("--pool-episodes", type=int, default=10, help="episodes per candidate pool (paper: 10)")
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 3, 5])
    p.add_argument("--png", type=Path, default=None, help="queries with their top-4 frames and the truth")
    p.add_argument("--png-queries", type=int, default=4)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    model = load_model(args.checkpoint, args.threads)
    horizons = tuple(h for h in args.horizons if 1 <= h <= model.config.horizon)
    if not horizons:
        raise ValueError(f"--horizons {args.horizons}: none in [1, {model.config.horizon}] (the model's)")
    source, episodes = held_out(args, model, args.steps)
    result = retrieval_eval(model, source, episodes, horizons=horizons, ks=KS, pool_episodes=args.pool_episodes)
    used = describe_source(args, model, source, episodes)
    print_table(result, used, args.pool_episodes)
    write_json(args.json, {**to_json(result, args, len(episodes)), "source": used})
    if args.png is not None:
        print(f"wrote {_png(model, source, episodes[:args.pool_episodes], max(horizons), args)}")
    return 0


def describe_source(args: argparse.Namespace, model: CapeModel, source: Any, episodes: list[int]) -> str:
    """What the figures were measured on: generated episodes, or which episodes of which file (a file is
    read from its first episode on, whatever split it was trained with: say when it is the training file)."""
    n = len(episodes)
    if args.data is None:
        return f"{n} held-out {args.env} episodes generated from seed {args.seed}"
    used = f"episodes 0-{n - 1} of {args.data.name} ({n} of its {source.num_episodes})"
    info = getattr(model, "checkpoint_info", None)
    trained_on = info.metadata.get("data") if info is not None else None
    if trained_on and Path(trained_on).resolve() == args.data.resolve():
        return used + ", the checkpoint's training file: not held out (its validation split is random)"
    return used


def print_table(result: RetrievalHits, used: str, pool_episodes: int) -> None:
    sizes = "/".join(str(s) for s in result.pool_sizes)
    print(f"future-state retrieval: {used}; pools of {pool_episodes} episodes "
          f"({sizes} frames), own frame removed; Hit@k in %")
    head = [f"{METHODS[m]} Hit@{k}" for m in METHODS for k in KS]
    print("   h  queries  " + "  ".join(f"{h:>16}" for h in head))
    for h, n in result.queries.items():
        cells = [result.hits[m][h][k] for m in METHODS for k in KS]
        print(f"{h:>4}  {n:>7}  " + "  ".join(f"{c:>16.1f}" for c in cells))


def to_json(result: RetrievalHits, args: argparse.Namespace, episodes: int) -> dict[str, Any]:
    """Hit@k keyed by method, then horizon ("1", "3", "5"), then "hit@k" (percent)."""
    out: dict[str, Any] = {m: {str(h): {f"hit@{k}": v for k, v in per_k.items()} for h, per_k in per_h.items()}
                           for m, per_h in result.hits.items()}
    out.update(queries={str(h): n for h, n in result.queries.items()}, pool_sizes=result.pool_sizes,
               episodes=episodes, pool_episodes=args.pool_episodes, seed=args.seed,
               checkpoint=str(args.checkpoint), data=str(args.data) if args.data else f"generated {args.env}")
    return out


def _png(model: CapeModel, source: Any, episodes: list[int], horizon: int, args: argparse.Namespace) -> Path:
    """A few queries of the first pool at the longest horizon, with their top-4 and the true frame."""
    frames, actions, bounds = pool(source, episodes)
    candidates = query_starts(bounds, horizon)
    rng = np.random.default_rng(args.seed)
    starts = np.sort(rng.choice(candidates, size=min(args.png_queries, len(candidates)), replace=False))
    top = top_matches(model, frames, actions, starts, horizon, k=min(4, len(frames) - 1))
    return save_retrieval_png(args.png, frames, starts, horizon, top)
