"""Issue 24 diagnostic: can the demo's conv stem learn the PushT block's angle at all, and from which signal?

Outside CAPE's model, on frames alone (64 px in, the demo encoder's stem: 32-64-128 channels, an 8 x 8 grid):

- `supervised`: the stem, flattened, and an MLP regress (sin, cos) of the angle directly: how many steps the
  angle takes when it is the target. `--front` puts a fixed oriented-gradient map before the stem (Sobel
  gradients as doubled-angle channels: a generic image filter, not a detector of any object).
- `autoencoder`: the stem, flattened, to a 128-number code, and a decoder redraws the 32 px frame with the
  foreground-weighted MSE of `cape train --recon-foreground` (`--foreground`, default 200; the pixel-only runs
  used 100): the reconstruction signal alone, with no contrastive objective or transformer between.
  `--decoder deconv` is `cape.heads.FrameDecoder`'s shape;
  `broadcast` is a spatial broadcast decoder (the code tiled over the grid with x / y channels, Watters et
  al. 2019). `--front` as above. At the end a ridge and an MLP probe read the angle and the block's xy from
  the code.
- `rotation`: no label and no decoder: the codes of a frame and of the same frame turned by a random angle
  predict that angle (a RotNet-style pretext on pairs); then the same probes.

Trains on the first 80 % of the episodes and scores on the rest. The data needs the full state (`cape data
pusht` writes it by default):

    cape data pusht --episodes 200 --seed 2 --out /tmp/pusht_full_seed2.safetensors
    PYTHONPATH=. python scripts/angle-premise.py --data /tmp/pusht_full_seed2.safetensors supervised --steps 400
    PYTHONPATH=. python scripts/angle-premise.py --data /tmp/pusht_full_seed2.safetensors autoencoder --steps 1500
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from cape.data.format import open_dataset
from cape.keypoints import KeypointNet
from cape.train.frame_targets import oriented_gradients
from cape.train.keypoints import Redraw


def frames_and_targets(path: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, torch.Tensor]:
    """64 px and 32 px frames in [-1, 1], targets (block x, block y, sin, cos) and the train/test split row."""
    ds = open_dataset(path)
    names = ds.meta.info.get("state_names", [])
    if ds.state is None or "block_angle" not in names:
        raise SystemExit(f"{path} has no block_angle in its state ({names}); write it with `cape data pusht`")
    raw = torch.from_numpy(ds.all_frames()).permute(0, 3, 1, 2).float() / 255
    x64, x32 = (F.interpolate(raw, size=s, mode="bilinear", antialias=True) * 2 - 1 for s in (64, 32))
    st = torch.from_numpy(ds.state)
    ang = st[:, names.index("block_angle")]
    y = torch.stack([st[:, names.index("block_x")], st[:, names.index("block_y")], ang.sin(), ang.cos()], 1)
    return x64, x32, y, int(ds.episode_ends[int(0.8 * ds.num_episodes) - 1]), torch.as_tensor(ds.episode_ends)


class Orient(nn.Module):
    """(B, 3, S, S) in [-1, 1] -> (B, 6, S, S): the frame and its oriented-gradient map (`cape train
    --recon-orient`'s target; the logs before 2026-12-21's session 18 padded the gradient with zeros, not the
    border's own pixels: a fixed frame of edges at the border, the same in every image)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, oriented_gradients((x + 1) / 2)], 1)


def stem(front: bool) -> nn.Sequential:
    layers: list[nn.Module] = [Orient()] if front else []
    width = 6 if front else 3
    for out in (32, 64, 128):
        layers += [nn.Conv2d(width, out, 3, 2, 1), nn.GroupNorm(8, out), nn.GELU(), nn.Conv2d(out, out, 3, padding=1),
                   nn.GELU()]
        width = out
    return nn.Sequential(*layers, nn.Flatten())


class Deconv(nn.Module):
    """code (B, 128) -> (B, C, S, S): a 4 x 4 grid and log2(S / 4) transposed convs (FrameDecoder's shape at 32)."""

    def __init__(self, width: int = 128, channels: int = 3, size: int = 32) -> None:
        super().__init__()
        self.width, self.grid = width, nn.Linear(128, width * 16)
        layers: list[nn.Module] = []
        ups = (size // 4).bit_length() - 1
        for i in range(ups):
            last = i == ups - 1
            layers += [nn.GELU(), nn.ConvTranspose2d(width >> i, channels if last else width >> (i + 1), 4, 2, 1)]
        self.up = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.up(self.grid(z).view(-1, self.width, 4, 4))


class Broadcast(nn.Module):
    """code (B, 128) -> (B, C, S, S): the code at every pixel beside its x / y, then stride-1 convs."""

    def __init__(self, size: int = 32, hidden: int = 64, channels: int = 3) -> None:
        super().__init__()
        c = torch.linspace(-1, 1, size)
        self.register_buffer("xy", torch.stack(torch.meshgrid(c, c, indexing="xy"))[None])
        self.net = nn.Sequential(nn.Conv2d(130, hidden, 1), nn.GELU(), nn.Conv2d(hidden, hidden, 3, padding=1),
                                 nn.GELU(), nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU(),
                                 nn.Conv2d(hidden, channels, 1))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        B, S = z.shape[0], self.xy.shape[-1]
        return self.net(torch.cat([z[:, :, None, None].expand(B, -1, S, S), self.xy.expand(B, -1, -1, -1)], 1))


def r2(pred: torch.Tensor, y: torch.Tensor) -> list[float]:
    return (1 - ((pred - y) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)).tolist()


def ridge_r2(z: torch.Tensor, y: torch.Tensor, split: int, lam: float = 1e-2) -> list[float]:
    a = torch.cat([(z - z[:split].mean(0)) / (z[:split].std(0) + 1e-6), torch.ones(len(z), 1)], 1)
    w = torch.linalg.solve(a[:split].T @ a[:split] + lam * split * torch.eye(a.shape[1]), a[:split].T @ y[:split])
    return r2(a[split:] @ w, y[split:])


def mlp_r2(z: torch.Tensor, y: torch.Tensor, split: int, steps: int = 3000) -> list[float]:
    zn = (z - z[:split].mean(0)) / (z[:split].std(0) + 1e-6)
    ym, ys = y[:split].mean(0), y[:split].std(0)
    mlp = nn.Sequential(nn.Linear(z.shape[1], 256), nn.GELU(), nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 4))
    def batch_loss() -> torch.Tensor:
        i = torch.randint(0, split, (256,))
        return F.mse_loss(mlp(zn[i]), (y[i] - ym) / ys)

    fit(torch.optim.AdamW(mlp.parameters(), 1e-3, weight_decay=1e-2), batch_loss, steps)
    with torch.no_grad():
        return r2(mlp(zn[split:]) * ys + ym, y[split:])


def fit(opt: torch.optim.Optimizer, batch_loss: Callable[[], torch.Tensor], steps: int,
        report: Callable[[int, torch.Tensor], None] | None = None, every: int = 100) -> None:
    """`steps` optimiser steps on `batch_loss()` (it draws its own batch), `report(step, loss)` every `every`."""
    for step in range(1, steps + 1):
        loss = batch_loss()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if report is not None and step % every == 0:
            report(step, loss)


def logged(what: str) -> Callable[[int, torch.Tensor], None]:
    t0 = time.time()
    return lambda step, loss: print(f"step {step}: {what} {loss.item():.4f} ({time.time() - t0:.0f} s)", flush=True)


def supervised(args: argparse.Namespace, x64: torch.Tensor, y: torch.Tensor, split: int) -> None:
    net = nn.Sequential(stem(args.front), nn.Linear(128 * 64, 256), nn.GELU(), nn.Linear(256, 2))
    t0 = time.time()

    def batch_loss() -> torch.Tensor:
        i = torch.randint(0, split, (64,))
        return F.mse_loss(net(x64[i]), y[i, 2:])

    def report(step: int, loss: torch.Tensor) -> None:
        with torch.no_grad():
            s, c = r2(net(x64[split:]), y[split:, 2:])
        print(f"step {step}: train MSE {loss.item():.3f}, test R² sin / cos {s:.2f} / {c:.2f} "
              f"({time.time() - t0:.0f} s)", flush=True)

    fit(torch.optim.AdamW(net.parameters(), args.lr), batch_loss, args.steps, report, every=50)


def autoencoder(args: argparse.Namespace, x64: torch.Tensor, x32: torch.Tensor, y: torch.Tensor, split: int) -> None:
    enc = nn.Sequential(stem(args.front), nn.Linear(128 * 64, 128))
    small = x32 if args.size == 32 else x64
    # `--target orient` redraws the frame's oriented-gradient map beside it (a HOG-like target, as MaskFeat's):
    # a blob at the block's place matches its pixels closely but not the directions of its edges
    with torch.no_grad():
        target = torch.cat([Orient()(small[j:j + 512]) for j in range(0, len(small), 512)]) \
            if args.target == "orient" else small
    channels = target.shape[1]
    dec = Broadcast(args.size, channels=channels) if args.decoder == "broadcast" else \
        Deconv(channels=channels, size=args.size)
    # `cape train --recon-foreground W`'s weight, 1 + W x the distance from the average frame in [0, 1] pixels;
    # these frames are in [-1, 1], twice that distance, hence W / 2
    weight = 1 + args.foreground / 2 * (small - small[:split].mean(0)).abs().mean(1, keepdim=True)
    def batch_loss() -> torch.Tensor:
        i = torch.randint(0, split, (64,))
        return ((dec(enc(x64[i])) - target[i]) ** 2 * weight[i]).mean()

    fit_and_probe(args, enc, dec, batch_loss, "reconstruction loss", x64, y, split)


def fit_and_probe(args: argparse.Namespace, enc: nn.Module, dec: nn.Module, batch_loss: Callable[[], torch.Tensor],
                  what: str, x64: torch.Tensor, y: torch.Tensor, split: int) -> None:
    """`args.steps` of `batch_loss` over the encoder and decoder, probes of the code every `--probe-every` steps
    and at the end."""
    log = logged(what)

    def report(step: int, loss: torch.Tensor) -> None:
        log(step, loss)
        if args.probe_every and step % args.probe_every == 0 and step < args.steps:
            probe(enc, x64, y, split)

    fit(torch.optim.AdamW([*enc.parameters(), *dec.parameters()], args.lr), batch_loss, args.steps, report)
    probe(enc, x64, y, split)


def rotated(x: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """x: (B, 3, S, S) in [-1, 1] turned by theta (B,) radians about the centre; what leaves the frame is white."""
    c, s = theta.cos(), theta.sin()
    affine = torch.stack([torch.stack([c, -s, torch.zeros_like(c)], 1), torch.stack([s, c, torch.zeros_like(c)], 1)], 1)
    grid = F.affine_grid(affine, list(x.shape), align_corners=False)
    return F.grid_sample(x - 1, grid, align_corners=False) + 1  # zero padding of x - 1: white


def rotation(args: argparse.Namespace, x64: torch.Tensor, y: torch.Tensor, split: int) -> None:
    """A pretext with no label (RotNet's, Gidaris et al. 2018, on pairs): the codes of a frame and of the same
    frame turned by a random angle tell that angle; then the probes read the block from the code."""
    enc = nn.Sequential(stem(args.front), nn.Linear(128 * 64, 128))
    head = nn.Sequential(nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 2))
    def batch_loss() -> torch.Tensor:
        i, theta = torch.randint(0, split, (64,)), (torch.rand(64) * 2 - 1) * torch.pi
        pred = head(torch.cat([enc(x64[i]), enc(rotated(x64[i], theta))], 1))
        return F.mse_loss(pred, torch.stack([theta.sin(), theta.cos()], 1))

    fit(torch.optim.AdamW([*enc.parameters(), *head.parameters()], args.lr), batch_loss, args.steps,
        logged("rotation loss"))
    probe(enc, x64, y, split)


def pairs(ends: torch.Tensor, split: int, n: int, gap: int) -> tuple[torch.Tensor, torch.Tensor]:
    """n (source, target) rows of the same training episode, the target 1..gap frames from the source."""
    t = torch.randint(0, split, (n,))
    e = torch.searchsorted(ends, t, right=True)
    start = torch.where(e > 0, ends[(e - 1).clamp(min=0)], torch.zeros_like(t))
    d = torch.randint(1, gap + 1, (n,)) * torch.where(torch.rand(n) < 0.5, 1, -1)
    return t, torch.minimum(torch.maximum(t + d, start), ends[e] - 1)


def keypoints(args: argparse.Namespace, x64: torch.Tensor, x32: torch.Tensor, y: torch.Tensor, split: int,
              ends: torch.Tensor) -> None:
    """Conditional redrawing (KeyNet, Jakab et al. 2018): frame t' from frame t's appearance and the K keypoints
    of both; only the keypoints carry what moved, so they must follow the block and the pusher."""
    kp = KeypointNet(args.k)  # `cape fit-keypoints`' net and decoder
    with torch.no_grad():
        target = torch.cat([Orient()(x32[j:j + 512]) for j in range(0, len(x32), 512)]) \
            if args.target == "orient" else x32
    dec = Redraw(args.k, sigma=0.1, channels=target.shape[1])
    weight = 1 + args.foreground / 2 * (x32 - x32[:split].mean(0)).abs().mean(1, keepdim=True)

    def batch_loss() -> torch.Tensor:
        s, t = pairs(ends, split, 64, args.gap)
        return ((dec(x64[s], kp(x64[s]), kp(x64[t])) - target[t]) ** 2 * weight[t]).mean()

    fit_and_probe(args, nn.Sequential(kp, nn.Flatten()), dec, batch_loss, "redraw loss", x64, y, split)


def codes(enc: nn.Module, x64: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([enc(x64[j:j + 512]) for j in range(0, len(x64), 512)])


def probe(enc: nn.Module, x64: torch.Tensor, y: torch.Tensor, split: int) -> None:
    z = codes(enc, x64)
    for name, fit in (("ridge", ridge_r2), ("MLP", mlp_r2)):
        bx, by, s, c = fit(z, y, split)
        print(f"{name} probe of the code, test R²: block x / y {bx:.2f} / {by:.2f}, sin / cos(angle) {s:.2f} / {c:.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a `cape data pusht` dataset with the full state")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    sub = p.add_subparsers(dest="mode", required=True)
    sup = sub.add_parser("supervised")
    ae = sub.add_parser("autoencoder")
    ae.add_argument("--decoder", choices=["deconv", "broadcast"], default="deconv")
    ae.add_argument("--foreground", type=float, default=200.0, help="as `cape train --recon-foreground`")
    ae.add_argument("--target", choices=["pixels", "orient"], default="pixels",
                    help="orient: the frame and its oriented-gradient map (Orient's 6 channels)")
    ae.add_argument("--probe-every", type=int, default=0, help="the probes of the code every N steps")
    ae.add_argument("--size", type=int, choices=[32, 64], default=32, help="side of the redrawn frame")
    kpt = sub.add_parser("keypoints")
    kpt.add_argument("-k", type=int, default=8, help="keypoints")
    kpt.add_argument("--gap", type=int, default=10, help="the target is 1..gap frames from the source")
    kpt.add_argument("--foreground", type=float, default=200.0, help="as `cape train --recon-foreground`")
    kpt.add_argument("--target", choices=["pixels", "orient"], default="pixels")
    kpt.add_argument("--probe-every", type=int, default=0)
    rot = sub.add_parser("rotation")
    for s in (sup, ae, rot, kpt):
        s.add_argument("--front", action="store_true", help="the fixed oriented-gradient map before the stem")
        s.add_argument("--steps", type=int, default=400)
        s.add_argument("--lr", type=float, default=1e-3)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    x64, x32, y, split, ends = frames_and_targets(args.data)
    if args.mode == "supervised":
        supervised(args, x64, y, split)
    elif args.mode == "keypoints":
        keypoints(args, x64, x32, y, split, ends.long())
    elif args.mode == "rotation":
        rotation(args, x64, y, split)
    else:
        autoencoder(args, x64, x32, y, split)


if __name__ == "__main__":
    main()
