"""Future-state retrieval (paper Appendix C): does the prediction from (o_t, a_{t:t+h-1}) find o_{t+h}?

Keys are the empty-action state tokens of every frame in a pool of held-out episodes; the query's own
frame is removed from the pool, for CAPE and for the zero-action baseline alike (the baseline query is
the current frame's own state token, which would otherwise trivially find itself).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from cape.data.format import Episode
from cape.model import CapeModel


class EpisodeSource(Protocol):
    """A native `Dataset`, or generated episodes behind the same interface."""

    def episode(self, i: int) -> Episode: ...


@dataclass
class RetrievalHits:
    # hits[method][h][k] = Hit@k in percent; method is "cape" or "zero_action"
    hits: dict[str, dict[int, dict[int, float]]] = field(default_factory=dict)
    queries: dict[int, int] = field(default_factory=dict)  # queries per horizon
    pool_sizes: list[int] = field(default_factory=list)


@torch.no_grad()
def embed_states(model: CapeModel, frames: np.ndarray, batch: int = 256) -> torch.Tensor:
    """frames: (P, h, w, 3) uint8 -> projected state tokens (P, p)."""
    out = [model.project(model.encode_state(model.context(torch.from_numpy(np.ascontiguousarray(frames[i:i + batch])))))
           for i in range(0, len(frames), batch)]
    return torch.cat(out)


@torch.no_grad()
def pool_ranks(model: CapeModel, frames: np.ndarray, actions: np.ndarray, bounds: list[tuple[int, int]],
               horizon: int, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Rank (0 = best) of the true future frame for every query of one pool, for CAPE and zero-action.

    frames: (P, h, w, 3) the whole pool; actions: (P, A) raw; bounds: episodes as [start, end) into the pool.
    """
    keys = embed_states(model, frames, batch)
    starts = query_starts(bounds, horizon)
    if len(starts) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    preds = predict_queries(model, frames, actions, starts, horizon, batch)
    q_idx, t_idx = torch.from_numpy(starts), torch.from_numpy(starts + horizon)
    return _ranks(preds, keys, q_idx, t_idx), _ranks(keys[q_idx], keys, q_idx, t_idx)


def query_starts(bounds: list[tuple[int, int]], horizon: int) -> np.ndarray:
    """Pool indices of every frame with `horizon` successors in its own episode."""
    return np.concatenate([np.arange(s, e - horizon) for s, e in bounds]).astype(np.int64)


@torch.no_grad()
def predict_queries(model: CapeModel, frames: np.ndarray, actions: np.ndarray, starts: np.ndarray,
                    horizon: int, batch: int = 256) -> torch.Tensor:
    """Projected predictions (Q, p) from frames[starts] and the `horizon` recorded actions after each."""
    window = torch.from_numpy(actions[starts[:, None] + np.arange(horizon)])  # (Q, h, A)
    preds = []
    for i in range(0, len(starts), batch):
        ctx = model.context(torch.from_numpy(np.ascontiguousarray(frames[starts[i:i + batch]])))
        z = model.predict(ctx, model.normalize_actions(window[i:i + batch]))[:, -1]
        preds.append(model.project(z))
    return torch.cat(preds)


@torch.no_grad()
def top_matches(model: CapeModel, frames: np.ndarray, actions: np.ndarray, starts: np.ndarray, horizon: int,
                k: int = 4) -> np.ndarray:
    """Pool indices (Q, k) of the k best-scoring frames for the queries at `starts`, own frame removed."""
    keys = embed_states(model, frames)
    scores = predict_queries(model, frames, actions, starts, horizon) @ keys.T
    scores[torch.arange(len(starts)), torch.from_numpy(starts)] = float("-inf")
    return scores.topk(k, dim=1).indices.numpy()


def _ranks(queries: torch.Tensor, keys: torch.Tensor, own: torch.Tensor, target: torch.Tensor) -> np.ndarray:
    scores = queries @ keys.T  # (Q, P)
    scores[torch.arange(len(own)), own] = float("-inf")  # remove the query's own frame from the pool
    true = scores[torch.arange(len(own)), target]
    return (scores > true[:, None]).sum(dim=1).numpy()


def retrieval_eval(model: CapeModel, ds: EpisodeSource, episodes: list[int], horizons: tuple[int, ...] = (1, 3, 5),
                   ks: tuple[int, ...] = (1, 5, 10), pool_episodes: int = 10) -> RetrievalHits:
    """Hit@k over pools of `pool_episodes` held-out episodes each (paper: 10 episodes, ~420 frames)."""
    result = RetrievalHits()
    ranks: dict[str, dict[int, list[np.ndarray]]] = {"cape": {h: [] for h in horizons},
                                                     "zero_action": {h: [] for h in horizons}}
    for p in range(0, len(episodes), pool_episodes):
        frames, actions, bounds = pool(ds, episodes[p:p + pool_episodes])
        result.pool_sizes.append(len(frames))
        for h in horizons:
            cape, zero = pool_ranks(model, frames, actions, bounds, h)
            ranks["cape"][h].append(cape)
            ranks["zero_action"][h].append(zero)
    for method, per_h in ranks.items():
        result.hits[method] = {}
        for h, parts in per_h.items():
            r = np.concatenate(parts)
            result.queries[h] = len(r)
            result.hits[method][h] = {k: float(100.0 * (r < k).mean()) if len(r) else 0.0 for k in ks}
    return result


def pool(ds: EpisodeSource, episodes: list[int]) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Frames (P, ...) and actions (P, A) of `episodes` back to back (a zero action closes each episode,
    never used: queries need `horizon` real successors), and each episode's [start, end) in the pool."""
    frames, actions, bounds, n = [], [], [], 0
    for i in episodes:
        ep = ds.episode(i)
        frames.append(ep.frames)
        actions.append(np.vstack([ep.actions, np.zeros((1, ep.actions.shape[1]), np.float32)]))
        bounds.append((n, n + len(ep.frames)))
        n += len(ep.frames)
    return np.concatenate(frames), np.concatenate(actions), bounds


def save_retrieval_png(path: str | Path, frames: np.ndarray, starts: np.ndarray, horizon: int,
                       top: np.ndarray, tile: int = 96) -> Path:
    """One row per query: its frame, the true frame h steps later, then the top-k retrieved frames.

    A retrieved frame that is the true one gets a green frame, any other a red one.
    """
    from PIL import Image, ImageDraw

    pad, head = 4, 14
    cols = 2 + top.shape[1]
    sheet = Image.new("RGB", (cols * (tile + pad) + pad, head + len(starts) * (tile + pad) + pad), "white")
    draw = ImageDraw.Draw(sheet)
    labels = ["query", f"truth t+{horizon}", *(f"top {i + 1}" for i in range(top.shape[1]))]
    for c, label in enumerate(labels):
        draw.text((pad + c * (tile + pad), 1), label, fill="black")
    for r, (start, row) in enumerate(zip(starts, top, strict=True)):
        y = head + pad + r * (tile + pad)
        for c, idx in enumerate([start, start + horizon, *row]):
            x = pad + c * (tile + pad)
            sheet.paste(Image.fromarray(frames[idx]).resize((tile, tile), Image.NEAREST), (x, y))
            if c >= 2:
                color = "lime" if idx == start + horizon else "red"
                draw.rectangle([x, y, x + tile - 1, y + tile - 1], outline=color, width=2)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path
