"""Issue 24 diagnostic: is the block's angle in a model's state tokens at all, or only not linearly?

The same held-out episodes as `cape eval probe` (the simulator's state used only to score), the state token
of every frame, and two readouts of sin/cos(block angle) and block x/y fitted on the first half of the
episodes and scored (R²) on the second: the probe's ridge, and a small MLP (2 x 256, GELU, AdamW, early
stopped on a tenth of the training frames).

    PYTHONPATH=. python scripts/probe-mlp.py --checkpoint cape/assets/pusht_pixels.safetensors --seed 2 --episodes 100
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from torch import nn

from cape.checkpoint import load_model
from cape.cli.common import held_out
from cape.cli.eval_probe import PROBE_STEPS
from cape.eval.probe import ridge_predict
from cape.state import state_feature_names, state_features

TARGETS = ("block_x", "block_y", "sin(block_angle)", "cos(block_angle)")


def tokens_and_targets(model, source, episodes, names, generator) -> tuple[np.ndarray, np.ndarray, list[str]]:
    xs, ys = [], []
    for e in episodes:
        ep = source.episode(e)
        with torch.no_grad():
            ctx = model.context(torch.from_numpy(np.ascontiguousarray(ep.frames)))
            xs.append(model.encode_state(ctx).float().numpy())
        ys.append(state_features(ep.state, tuple(names), generator))
    return np.concatenate(xs), np.concatenate(ys), state_feature_names(tuple(names), generator)


def mlp_predict(xtr: np.ndarray, ytr: np.ndarray, xte: np.ndarray, steps: int, seed: int) -> np.ndarray:
    torch.manual_seed(seed)
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
    ymu, ysd = ytr.mean(0), ytr.std(0) + 1e-6
    x, y = torch.tensor((xtr - mu) / sd, dtype=torch.float32), torch.tensor((ytr - ymu) / ysd, dtype=torch.float32)
    n_val = len(x) // 10
    perm = torch.randperm(len(x))
    val, tr = perm[:n_val], perm[n_val:]
    net = nn.Sequential(nn.Linear(x.shape[1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(),
                        nn.Linear(256, y.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    best, best_state = float("inf"), {k: t.clone() for k, t in net.state_dict().items()}
    for step in range(steps):
        idx = tr[torch.randint(len(tr), (256,))]
        loss = ((net(x[idx]) - y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 99:
            with torch.no_grad():
                v = float(((net(x[val]) - y[val]) ** 2).mean())
            if v < best:
                best, best_state = v, {k: t.clone() for k, t in net.state_dict().items()}
    net.load_state_dict(best_state)
    with torch.no_grad():
        return net(torch.tensor((xte - mu) / sd, dtype=torch.float32)).numpy() * ysd + ymu


def r2(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 1 - ((pred - y) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    model = load_model(args.checkpoint, args.threads)
    ns = SimpleNamespace(env="pusht", data=None, episodes=args.episodes, seed=args.seed, image_size=None,
                         checkpoint=args.checkpoint)
    source, episodes = held_out(ns, model, PROBE_STEPS)
    names, generator = source.spec.state_names, source.spec.generator
    half = len(episodes) // 2
    xtr, ytr, feats = tokens_and_targets(model, source, episodes[:half], names, generator)
    xte, yte, _ = tokens_and_targets(model, source, episodes[half:], names, generator)
    cols = [feats.index(t) for t in TARGETS]
    ytr, yte = ytr[:, cols], yte[:, cols]
    ridge = r2(ridge_predict(xtr, ytr, xte)[0], yte)
    mlp = r2(mlp_predict(xtr, ytr, xte, args.steps, args.seed), yte)
    rows = {t: {"ridge": float(a), "mlp": float(b)} for t, a, b in zip(TARGETS, ridge, mlp, strict=True)}
    for t, r in rows.items():
        print(f"{t:18s} ridge {r['ridge']:6.3f}   mlp {r['mlp']:6.3f}")
    if args.json:
        args.json.write_text(json.dumps({"checkpoint": str(args.checkpoint), "seed": args.seed,
                                         "frames": [len(xtr), len(xte)], "r2": rows}, indent=2))


if __name__ == "__main__":
    main()
