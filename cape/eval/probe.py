"""A linear probe of what the model's tokens hold: ridge R² per state feature, split by episode.

Up to five places are probed on the same frames: the encoder's tokens (before the context layers), the context
tokens c_t, the empty-action state token z_t, with a keypoint net its K points, and the prediction ẑ_{t+h}
after the recorded actions a_{t:t+h-1} (scored against the true state at t + h). Each feature of the dataset's
`state` (angles as sin/cos, `cape.state`) gets R² = 1 - SSE / SST on the test episodes; the ridge strength is
chosen on a part of the training episodes. A low R² where the frames clearly show a quantity says the model does not
represent it — what `cape eval mpc` then cannot plan for. Beside the predicted tokens, the "copy" column
scores the true state at t as the prediction of t + h (a model that moves nothing), and the "*" columns
both on the half of the rows where the non-pusher state moves most: a predictor that has learned how
actions move the world beats copy there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from cape.data.format import Episode
from cape.model import CapeModel
from cape.state import pusher_mask, state_feature_names, state_features

SITES = ("encoder", "context", "state", "keypoints", "predicted")
ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


@dataclass
class ProbeResult:
    features: tuple[str, ...]
    r2: dict[str, list[float]] = field(default_factory=dict)  # site -> R² per feature
    alpha: dict[str, float] = field(default_factory=dict)  # site -> chosen ridge strength
    train_episodes: int = 0
    test_episodes: int = 0
    samples: dict[str, int] = field(default_factory=dict)  # site -> test rows
    horizon: int = 0

    def summary(self) -> dict:
        return {"features": list(self.features), "r2": {s: dict(zip(self.features, v, strict=True))
                                                         for s, v in self.r2.items()},
                "alpha": self.alpha, "train_episodes": self.train_episodes, "test_episodes": self.test_episodes,
                "test_samples": self.samples, "predicted_horizon": self.horizon}

    def table(self) -> str:
        w = max(len(f) for f in self.features)
        head = f"{'feature':<{w}} " + " ".join(f"{s:>10}" for s in self.r2)
        rows = [f"{f:<{w}} " + " ".join(f"{self.r2[s][i]:>10.3f}" for s in self.r2)
                for i, f in enumerate(self.features)]
        return "\n".join([head, *rows])


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
             alphas: Sequence[float] = ALPHAS) -> tuple[np.ndarray, float]:
    """Ridge from (n, D) to (n, F), alpha picked on the last fifth of the training rows -> (R² (F,), alpha)."""
    pred, alpha = ridge_predict(x_train, y_train, x_test, alphas)
    return _r2(pred, y_test), alpha


def ridge_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray,
                  alphas: Sequence[float] = ALPHAS) -> tuple[np.ndarray, float]:
    """The ridge's predictions (n_test, F) for `x_test`, and its alpha.

    Rows of one episode must be contiguous in `x_train` so the inner split is by episode, more or less.
    """
    cut = max(1, int(0.8 * len(x_train)))
    scores = [_r2(_fit_predict(x_train[:cut], y_train[:cut], x_train[cut:], a), y_train[cut:]).mean()
              for a in alphas]
    alpha = float(alphas[int(np.nanargmax(scores))])
    return _fit_predict(x_train, y_train, x_test, alpha), alpha


def _fit_predict(x: np.ndarray, y: np.ndarray, x_new: np.ndarray, alpha: float) -> np.ndarray:
    """Standardised inputs, centred targets; the dual (n x n) solve when D > n."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xs, xn = (x - mu) / sd, (x_new - mu) / sd
    ym = y.mean(0)
    n, d = xs.shape
    scale = alpha * max(d, 1) / 100.0  # a penalty that means the same for 64 and 8,192 inputs
    if d > n:
        coef = xs.T @ np.linalg.solve(xs @ xs.T + scale * np.eye(n), y - ym)
    else:
        coef = np.linalg.solve(xs.T @ xs + scale * np.eye(d), xs.T @ (y - ym))
    return xn @ coef + ym


def _r2(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    sst = ((y - y.mean(0)) ** 2).sum(0)
    return 1.0 - ((pred - y) ** 2).sum(0) / np.maximum(sst, 1e-12)


@torch.no_grad()
def site_inputs(model: CapeModel, ep: Episode, horizon: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """One episode -> per site (inputs (n, D), the row of the episode's state each input is scored on (n,))."""
    frames = torch.from_numpy(np.ascontiguousarray(ep.frames))
    feats = model.features(frames)  # (T + 1, tokens, e)
    ctx = model.context(frames)
    n = len(frames)
    frames_idx = np.arange(n)
    out = {"encoder": (feats.flatten(1).float().numpy(), frames_idx),
           "context": (ctx.tokens.flatten(1).float().numpy(), frames_idx),
           "state": (model.encode_state(ctx).float().numpy(), frames_idx)}
    if ctx.keypoints is not None:
        out["keypoints"] = (ctx.keypoints.flatten(1).float().numpy(), frames_idx)
    starts = np.arange(n - horizon)
    if len(starts):
        acts = torch.from_numpy(np.stack([ep.actions[t:t + horizon] for t in starts])).float()
        z = model.predict_final(ctx.select(torch.from_numpy(starts)), model.normalize_actions(acts))
        out["predicted"] = (z.float().numpy(), starts + horizon)
    return out


def run_probe(model: CapeModel, episode: Callable[[int], Episode], episodes: Sequence[int],
              state_names: Sequence[str], horizon: int | None = None, sites: Sequence[str] = SITES,
              generator: str | None = None) -> ProbeResult:
    """Probe `episodes` (first half trains the ridge, second half tests it) at every site; `generator`
    adds its derived features (cape.state.register_derived)."""
    h = horizon or model.config.horizon
    half = max(1, len(episodes) // 2)
    rows: dict[str, dict[str, list[np.ndarray]]] = {s: {"xtr": [], "ytr": [], "xte": [], "yte": []} for s in sites}
    starts_te: list[np.ndarray] = []  # the true state at t of each predicted test row (the copy baseline)
    for i, e in enumerate(episodes):
        ep = episode(e)
        if ep.state is None:
            raise ValueError(f"episode {e} has no state column: the probe needs the true state")
        y = state_features(ep.state, tuple(state_names), generator)
        split = "tr" if i < half else "te"
        for site, (x, idx) in site_inputs(model, ep, h).items():
            if site in rows:
                rows[site]["x" + split].append(x)
                rows[site]["y" + split].append(y[idx])
                if site == "predicted" and split == "te":
                    starts_te.append(y[idx - h])
    res = ProbeResult(state_feature_names(tuple(state_names), generator), train_episodes=half,
                      test_episodes=len(episodes) - half, horizon=h)
    for site, r in rows.items():
        if r["xtr"] and r["xte"]:
            xtr, ytr, xte, yte = (np.concatenate(r[k]).astype(np.float64) for k in ("xtr", "ytr", "xte", "yte"))
            pred, alpha = ridge_predict(xtr, ytr, xte)
            res.r2[site], res.alpha[site], res.samples[site] = _r2(pred, yte).tolist(), alpha, len(xte)
            if site == "predicted":
                _add_copy_baseline(res, pred, yte, np.concatenate(starts_te), res.features)
    return res


def _add_copy_baseline(res: ProbeResult, pred: np.ndarray, y: np.ndarray, y_start: np.ndarray,
                       names: Sequence[str]) -> None:
    """"copy": the true state at t as the prediction of t + h (a model that moves nothing); "*" columns:
    the same on the half of the rows where the non-pusher features move most — where actions matter."""
    res.r2["copy"] = _r2(y_start, y).tolist()
    moving = ~pusher_mask(names)
    motion = np.linalg.norm(((y - y_start) / (y.std(0) + 1e-9))[:, moving], axis=1) if moving.any() else None
    if motion is None or len(motion) < 4:
        return
    top = motion > np.median(motion)
    res.r2["predicted*"], res.r2["copy*"] = _r2(pred[top], y[top]).tolist(), _r2(y_start[top], y[top]).tolist()
    res.samples["predicted*"] = int(top.sum())
