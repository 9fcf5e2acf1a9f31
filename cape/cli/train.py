"""`cape train`: train a preset on a native dataset."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train CAPE with the goal-convergent contrastive objective")
    p.add_argument("--preset", default="demo", help="paper | demo | tiny")
    p.add_argument("--data", required=True, help="native dataset file")
    p.add_argument("--out", required=True, help="run folder (model.safetensors, log.jsonl, curve.png)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--n-group", type=int, default=8, help="groups of --group-size samples per batch")
    p.add_argument("--group-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--grad-clip", type=float, default=1.0)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast")
    p.add_argument("--no-swap-negatives", action="store_true", help="ablation: no swapped-action negatives")
    p.add_argument("--no-context-encoder", action="store_true", help="ablation: 0 context-encoder layers")
    p.add_argument("--direct-alignment", action="store_true",
                   help="ablation: align (o_t, a_{t:t+H-1}) with the state of o_{t+H} instead of goal-convergent pairs")
    p.add_argument("--state-weight", type=float, default=0.0,
                   help="weight of the auxiliary state regression (needs a `state` column; 0 = the paper's loss)")
    p.add_argument("--no-derived-state", action="store_true",
                   help="state head: only the state column (angles as sin/cos), not the generator's derived "
                        "features (PushT: the T's keypoints)")
    p.add_argument("--recon-weight", type=float, default=0.0, metavar="W",
                   help="weight of a frame decoder that redraws each context frame from its state token and each "
                        "future frame from its prediction (pixels only; 0 = none)")
    p.add_argument("--recon-size", type=int, default=None, metavar="PX",
                   help="side of the frames the decoder redraws (4 x a power of two; default 32)")
    p.add_argument("--recon-patches", action="store_true",
                   help="with --recon-weight: also each context token redraws its own patch of the frame, so the "
                        "encoder keeps local shape (the state token then gathers it)")
    p.add_argument("--recon-orient", action="store_true",
                   help="with --recon-weight: the decoder also redraws each frame's oriented-gradient map (a "
                        "HOG-like target), so a token must know which way an object's edges point, not only where "
                        "it is")
    p.add_argument("--recon-foreground", type=float, default=0.0, metavar="W",
                   help="with --recon-weight: a pixel weighs 1 + W x its distance from the data's average frame, "
                        "so the robot and the objects count more than the still background (0 = all alike)")
    p.add_argument("--state-motion-weight", type=float, default=0.0, metavar="W",
                   help="with --state-weight: predicted-state rows weigh 1 + W x how far the non-pusher features "
                        "move (over its mean), so pushes that move the block count more (0 = all alike)")
    p.add_argument("--predict-weight", type=float, default=0.0, metavar="W",
                   help="weight of a latent prediction loss (LeWM): each sample's earlier branch forecasts the later "
                        "branch's state token, end to end, with SIGReg against collapse (0 = none)")
    p.add_argument("--sigreg-weight", type=float, default=0.1, metavar="W",
                   help="with --predict-weight: weight of SIGReg, which keeps the state tokens near an isotropic "
                        "Gaussian (LeWM: 0.1)")
    p.add_argument("--inverse-weight", type=float, default=0.0, metavar="W",
                   help="weight of an inverse dynamics loss (PLDM): the state tokens of two frames of a window name "
                        "the actions between them, end to end into the encoder; the head it trains plans with "
                        "`cape eval mpc --planner inverse` (0 = none)")
    p.add_argument("--hard-negatives", action="store_true",
                   help="PushT data: add each target frame re-rendered with only its block turned or moved as a "
                        "negative (the paper's negatives off this switch)")
    p.add_argument("--mined-negatives", type=int, default=0, metavar="N",
                   help="any data, with a trainable encoder: N targets of each batch (spread over its groups) "
                        "each bring the frame of another episode that the model's own tokens find nearest, an "
                        "extra negative for every anchor (hard-negative mining from the frames alone, no "
                        "simulator; not with --hard-negatives; 0 = none)")
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    again = p.add_mutually_exclusive_group()  # an existing run in --out: continue it or replace it, never mix
    again.add_argument("--resume", action="store_true", help="continue from --out's checkpoint and optimizer state")
    again.add_argument("--overwrite", action="store_true",
                       help="replace the run already in --out (its model, optimizer state and log)")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="fine-tune from this checkpoint (its preset and action statistics; --preset is ignored) "
                        "with a fresh optimizer and schedule, e.g. the bundled demo on your own PushT data")
    p.add_argument("--renormalize-actions", action="store_true",
                   help="with --init: normalise actions with this data's mean and std instead of the checkpoint's "
                        "(for data on another scale; the trainer warns when they are far apart)")
    p.add_argument("--no-pretrained", action="store_true", help="random encoder weights (tests, benchmarks)")
    p.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    import torch

    from cape.config import CapeConfig
    from cape.train.config import TrainConfig
    from cape.train.run_folder import check_data, check_out, clear_run
    from cape.train.trainer import Trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    _check_flags(args)
    check_data(Path(args.data))
    check_out(Path(args.out), args.resume, args.overwrite)
    model_cfg = CapeConfig.preset(args.preset)
    if args.no_context_encoder:
        model_cfg = model_cfg.replace(n_ctx_layers=0)
    cfg = TrainConfig(steps=args.steps, n_group=args.n_group, group_size=args.group_size, lr=args.lr,
                      weight_decay=args.weight_decay, warmup=args.warmup, grad_clip=args.grad_clip, bf16=args.bf16,
                      swap_negatives=not args.no_swap_negatives,
                      pairing="direct" if args.direct_alignment else "goal_convergent",
                      val_every=args.val_every, ckpt_every=args.ckpt_every, seed=args.seed,
                      state_weight=args.state_weight, state_derived=not args.no_derived_state,
                      hard_negatives=args.hard_negatives, mined_negatives=args.mined_negatives,
                      state_motion_weight=args.state_motion_weight,
                      recon_weight=args.recon_weight, recon_foreground=args.recon_foreground,
                      recon_patches=args.recon_patches, recon_orient=args.recon_orient,
                      predict_weight=args.predict_weight, sigreg_weight=args.sigreg_weight,
                      inverse_weight=args.inverse_weight,
                      **({} if args.recon_size is None else {"recon_size": args.recon_size}))
    trainer = Trainer(model_cfg, args.data, args.out, cfg, resume=args.resume, pretrained=not args.no_pretrained,
                      metadata={"init": args.init,
                                "command": "cape train " + " ".join(_argv())}, init=args.init,
                      renormalize_actions=args.renormalize_actions)
    if args.overwrite and trainer.rank == 0:
        clear_run(trainer.out)  # only now: a run that fails to start keeps the old files
    history = trainer.run()
    if trainer.rank == 0 and history:
        last = history[-1]
        extra = "  ".join(f"{k}={v:.1f}" for k, v in last.items() if k.startswith("val_"))
        print(f"done: step {last['step']}  loss {last['loss']:.3f}  acc {last['accuracy']:.2f}  "
              f"{last['samples_per_s']:.0f} samples/s  {extra}")
        print(f"model: {trainer.out / 'model.safetensors'}")
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()
    return 0


def _check_flags(args: argparse.Namespace) -> None:
    if args.init and args.no_context_encoder:
        raise ValueError("--no-context-encoder changes the architecture: it cannot be combined with --init")
    if args.renormalize_actions and not args.init:
        raise ValueError("--renormalize-actions applies to --init (a new run always uses its data's statistics)")


def _argv() -> list[str]:
    import sys

    return sys.argv[2:] if len(sys.argv) > 2 else []
