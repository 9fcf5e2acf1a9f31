"""`cape data ENV` (every registered environment, cape/envs) and `cape data lerobot`: build native datasets."""

from __future__ import annotations

import argparse
import sys

from cape.cli.common import options
from cape.data.lerobot import ACTION_KINDS, DEFAULT_STATE_KEY
from cape.envs import env_names, env_tasks, recording, registered
from cape.envs.base import STATE_VIEWS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="generate or import datasets")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="SOURCE")
    for name in env_names():
        _register_env(dsub, name)
    for family, tasks in env_tasks().items():
        _register_family(dsub, family, tasks)
    le = dsub.add_parser("lerobot", help="import a local LeRobot v3 dataset folder")
    le.add_argument("root", help="dataset folder holding meta/info.json")
    le.add_argument("--out", required=True)
    le.add_argument("--camera", default=None, help="video key, e.g. observation.images.top (default: the first)")
    le.add_argument("--action-key", default="action")
    le.add_argument("--state-key", default=DEFAULT_STATE_KEY,
                    help=f"the state column (default {DEFAULT_STATE_KEY}, where the dataset has one)")
    le.add_argument("--no-state", dest="state_key", action="store_const", const=None, help="import no state")
    le.add_argument("--actions", choices=ACTION_KINDS, default=None,
                    help="what the action column holds: moves from the current pose (relative) or targets "
                         "(absolute); LeRobot does not record it, and the model's action contract reports it")
    le.add_argument("--image-size", type=int, default=96)
    le.add_argument("--stride", type=int, default=1,
                    help="keep every k-th frame and the action of the first frame of each window")
    le.add_argument("--max-episodes", type=int, default=None)
    le.set_defaults(func=_lerobot)


def _register_env(dsub: argparse._SubParsersAction, name: str, help_: str | None = None) -> argparse.ArgumentParser:
    d = recording.GeneratorConfig()
    g = dsub.add_parser(name, help=help_ or registered(name).summary)
    g.add_argument("--episodes", type=int, default=d.episodes)
    g.add_argument("--seed", type=int, default=d.seed)
    g.add_argument("--out", required=True, help="output dataset file (.safetensors)")
    g.add_argument("--steps", type=int, default=d.steps, help="model steps per episode")
    g.add_argument("--stride", type=int, default=d.stride,
                   help="simulator steps per model step (default: the environment's; PushT: 5)")
    g.add_argument("--image-size", type=int, default=d.image_size)
    g.add_argument("--workers", type=int, default=d.workers)
    g.add_argument("--state", choices=STATE_VIEWS, default=d.state,
                   help="the state column: every state name (full), or the robot's own alone, as a real robot "
                        "dataset records it (agent; PushT: the pusher's xy, no block pose)")
    g.set_defaults(func=_generate, env=name)
    return g


class _TaskEnv(argparse.Action):
    """`cape data metaworld --task push-v3`: the environment registered for the family's task."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        namespace.env = env_tasks()[namespace.family][str(values)]


def _register_family(dsub: argparse._SubParsersAction, family: str, tasks: dict[str, str]) -> None:
    """One command for a family of environments (`cape data metaworld`), the task as an option."""
    g = _register_env(dsub, family, f"generate {family} trajectories (--task: {', '.join(tasks)})")
    g.add_argument("--task", required=True, choices=list(tasks), action=_TaskEnv)
    g.set_defaults(env=None, family=family)  # defaults are set before the options are read


def _generate(args: argparse.Namespace) -> int:
    cfg = options(recording.GeneratorConfig, args)
    stats = recording.generate_dataset(args.env, cfg, args.out)
    print(f"wrote {args.out}: {stats['episodes']} episodes, {stats['frames']} frames; "
          f"block moves in {100 * stats['block_moving_share']:.1f} % of steps")
    return 0


def _lerobot(args: argparse.Namespace) -> int:
    from cape.data.lerobot import LeRobotImport, import_lerobot

    spec = LeRobotImport(root=args.root, camera=args.camera, action_key=args.action_key,
                         state_key=args.state_key, image_size=args.image_size, stride=args.stride,
                         max_episodes=args.max_episodes, actions=args.actions)
    stats = import_lerobot(spec, args.out)
    print(f"wrote {args.out}: {stats['episodes']} episodes, {stats['frames']} frames from camera {stats['camera']}")
    print(f"state: {stats['state_key']} {stats['state_names']}" if stats["state_key"] else
          "state: none (the dataset has no observation.state; --state-key names another column)")
    if stats["actions"] is None:
        print("warning: the actions' meaning is not recorded (relative moves or absolute targets?): pass --actions "
              "relative|absolute, or the model's action contract reports relative: null", file=sys.stderr)
    return 0
