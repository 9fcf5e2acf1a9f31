#!/usr/bin/env python
"""Experiment (docs/evaluation.md, session 9): fine-tune a model on its state head's loss ALONE — the frame's
pose read from the empty-action state token, the contrastive loss dropped. It reads frames better than any
model trained with the contrastive loss, and wrecks the latent space (retrieval); kept to reproduce that.

    python scripts/finetune-state-only.py checkpoints/pusht_state_head_kp5m.safetensors /tmp/state_only.safetensors \
        --data data/pusht_train.safetensors --steps 2000
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cape.checkpoint import load_checkpoint, save_checkpoint
from cape.data import open_dataset
from cape.state import cost_weights, dataset_state_names, state_features


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("init")
    p.add_argument("out")
    p.add_argument("--data", required=True)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    args = p.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model, ds = load_checkpoint(args.init), open_dataset(args.data)
    names = dataset_state_names(ds.meta.info, ds.state.shape[1])
    feats = state_features(ds.state, names, ds.meta.info.get("generator"))
    target = torch.tensor((feats - model.state_mean.numpy()) / model.state_std.numpy(), dtype=torch.float32)
    weight = torch.tensor(cost_weights(model.config.state_features) * len(model.config.state_features))
    opt = torch.optim.AdamW(model.parameters(), args.lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, args.lr, total_steps=args.steps, pct_start=0.03)
    rng, frames = np.random.default_rng(0), ds.all_frames()
    model.train()
    for step in range(1, args.steps + 1):
        idx = np.sort(rng.choice(len(target), args.batch, replace=False))
        pred = model.read_state(model.encode_state(model.context(torch.from_numpy(frames[idx]))))
        loss = (((pred - target[idx]) ** 2) * weight).mean()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if step % 250 == 0 or step == args.steps:
            print(f"step {step} loss {loss.item():.4f}", flush=True)
            save_checkpoint(model.eval(), args.out, metadata={**model.checkpoint_info.metadata, "step": step,
                                                              "recipe": "scripts/finetune-state-only.py"})
            model.train()


if __name__ == "__main__":
    main()
