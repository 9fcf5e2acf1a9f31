"""`cape data pusht` and `cape data lerobot`: build native datasets."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="generate or import datasets")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="SOURCE")
    g = dsub.add_parser("pusht", help="generate PushT trajectories with the gym-pusht simulator")
    g.add_argument("--episodes", type=int, default=1000)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True, help="output dataset file (.safetensors)")
    g.add_argument("--steps", type=int, default=40, help="model steps per episode")
    g.add_argument("--stride", type=int, default=5, help="simulator steps per model step")
    g.add_argument("--image-size", type=int, default=96)
    g.add_argument("--workers", type=int, default=2)
    g.set_defaults(func=_pusht)
    le = dsub.add_parser("lerobot", help="import a local LeRobot v3 dataset folder")
    le.add_argument("root", help="dataset folder holding meta/info.json")
    le.add_argument("--out", required=True)
    le.add_argument("--camera", default=None, help="video key, e.g. observation.images.top (default: the first)")
    le.add_argument("--action-key", default="action")
    le.add_argument("--state-key", default=None)
    le.add_argument("--image-size", type=int, default=96)
    le.add_argument("--stride", type=int, default=1,
                    help="keep every k-th frame and the action of the first frame of each window")
    le.add_argument("--max-episodes", type=int, default=None)
    le.set_defaults(func=_lerobot)


def _pusht(args: argparse.Namespace) -> int:
    from cape.data.pusht import GeneratorConfig, generate_dataset

    cfg = GeneratorConfig(episodes=args.episodes, steps=args.steps, stride=args.stride,
                          image_size=args.image_size, seed=args.seed, workers=args.workers)
    stats = generate_dataset(cfg, args.out)
    print(f"wrote {args.out}: {stats['episodes']} episodes, {stats['frames']} frames; "
          f"block moves in {100 * stats['block_moving_share']:.1f} % of steps")
    return 0


def _lerobot(args: argparse.Namespace) -> int:
    from cape.data.lerobot import LeRobotImport, import_lerobot

    spec = LeRobotImport(root=args.root, camera=args.camera, action_key=args.action_key,
                         state_key=args.state_key, image_size=args.image_size, stride=args.stride,
                         max_episodes=args.max_episodes)
    stats = import_lerobot(spec, args.out)
    print(f"wrote {args.out}: {stats['episodes']} episodes, {stats['frames']} frames from camera {stats['camera']}")
    return 0
